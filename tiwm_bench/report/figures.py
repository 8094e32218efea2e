"""Fig. 2 (validation ADE and training loss vs epoch, every trained planner) and Fig. 3 (one planner's long
run) as PNGs, from the records' metrics.jsonl histories. Matplotlib is imported only when a figure is drawn,
without pyplot and under the default style; the PNGs carry no timestamp or software tag, so the same inputs
give the same bytes."""

from __future__ import annotations

import io
import math
import statistics
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from tiwm_bench.model.variants import VARIANT_NAMES
from tiwm_bench.report.aggregate import DASH, aggregate, mean_std
from tiwm_bench.report.records import BASELINE_ORDER, PlannerRecord, planner_groups, seeds_of, trained_groups
from tiwm_data.core.errors import ConfigError
from tiwm_data.storage.writer import atomic_write_bytes

#: Figures switch to a log epoch axis beyond this many epochs (long runs, paper Fig. 3).
LOG_EPOCH_AXIS_ABOVE: Final[int] = 50
FIGURE_DPI: Final[int] = 100


def _color(planner: str, index: int) -> str:
    """Fixed colours for the known planners so a variant keeps its colour across reports."""
    if planner in VARIANT_NAMES:
        return f"C{VARIANT_NAMES.index(planner)}"
    if planner in BASELINE_ORDER:
        return f"C{len(VARIANT_NAMES) + BASELINE_ORDER.index(planner)}"
    return f"C{(len(VARIANT_NAMES) + len(BASELINE_ORDER) + index) % 10}"


def _series(group: Sequence[PlannerRecord], key: str) -> tuple[list[int], list[float], list[float], list[float]]:
    """(epochs, mean, min, max) of `key` over the epochs where every seed has a value."""
    tables: list[dict[int, Any]] = [{line["epoch"]: line.get(key) for line in r.history} for r in group]
    epochs = sorted(e for e in set.intersection(*(set(t) for t in tables)) if all(t[e] is not None for t in tables))
    values = [[float(t[e]) for t in tables] for e in epochs]
    return epochs, [statistics.fmean(v) for v in values], [min(v) for v in values], [max(v) for v in values]


def _plot_series(ax: Any, group: Sequence[PlannerRecord], key: str, label: str, color: str, style: str = "-") -> int:
    epochs, mean, low, high = _series(group, key)
    if not epochs:
        return 0
    marker = "o" if len(epochs) <= 20 else None  # a few epochs would otherwise be an invisible line
    ax.plot(epochs, mean, style, color=color, label=label, marker=marker, markersize=3, linewidth=1.4)
    if len(group) > 1:
        ax.fill_between(epochs, low, high, color=color, alpha=0.18, linewidth=0)
    return epochs[-1]


def figure_footer(records: Sequence[PlannerRecord]) -> str:
    """The stamp under a figure (and beside Fig. 3 in report.md): data hash(es), profiles, epochs, seeds."""
    hashes = sorted({r.dataset_hash[:12] for r in records if r.dataset_hash}) or ["unknown"]
    profiles = sorted({r.profile for r in records if r.profile}) or [DASH]
    seeds = "; ".join(f"{g[0].planner} {','.join(map(str, seeds_of(g))) or DASH}" for g in planner_groups(records))
    trained = sorted({r.last_epoch for r in records if r.history})
    epochs = DASH if not trained else str(trained[0]) if len(trained) == 1 else f"{trained[0]}–{trained[-1]}"
    return (f"data {'/'.join(hashes)}{' (MIXED)' if len(hashes) > 1 else ''} | profile {'/'.join(profiles)} | "
            f"epochs {epochs} | seeds: {seeds}")


def _new_figure(title: str, footer: str) -> tuple[Any, Any, Any]:
    from matplotlib.figure import Figure  # no pyplot: no global state, Agg canvas on savefig

    fig = Figure(figsize=(12.0, 4.8), dpi=FIGURE_DPI)
    left, right = fig.subplots(1, 2)
    fig.suptitle(title, fontsize=11)
    fig.text(0.01, 0.01, "\n".join(textwrap.wrap(footer, 230)), fontsize=7, color="0.35", ha="left", va="bottom")
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88, bottom=0.18, wspace=0.22)
    from matplotlib.ticker import MaxNLocator

    for ax in (left, right):
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
        ax.grid(True, alpha=0.3)
    return fig, left, right


def _finish(fig: Any, axes: Sequence[Any], last_epoch: int, path: Path) -> Path:
    for ax in axes:
        if last_epoch > LOG_EPOCH_AXIS_ABOVE:
            ax.set_xscale("log")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    buffer = io.BytesIO()
    # No "Software" tag and no timestamp: the same inputs give the same bytes.
    fig.savefig(buffer, format="png", dpi=FIGURE_DPI, metadata={"Software": None})
    atomic_write_bytes(Path(path), buffer.getvalue())
    return Path(path)


def _no_history_note(ax: Any) -> None:
    ax.text(0.5, 0.5, "no training history (metrics.jsonl)", ha="center", va="center", transform=ax.transAxes,
            color="0.4")


def figure2(records: Sequence[PlannerRecord], path: str | Path) -> Path:
    """Fig. 2: validation ADE (MAX, m) and training loss vs epoch, one line per TIWM variant (mean over
    seeds, min–max band); the baselines but stationary as horizontal lines at their eval ADE. Returns `path`."""
    import matplotlib.style

    # Curves for the TIWM runs; the baselines (their epochs and losses are other units) as lines at
    # their eval ADE. With no TIWM run, every history is a curve.
    trained = [g for g in trained_groups(records) if g[0].kind == "tiwm"] or trained_groups(records)
    curves = {g[0].planner for g in trained}
    with matplotlib.style.context("default"):  # ignore the user's matplotlibrc: same inputs, same image
        fig, ade_ax, loss_ax = _new_figure("Validation ADE and training loss vs epoch", figure_footer(records))
        last = 0
        for index, group in enumerate(trained):
            color = _color(group[0].planner, index)
            style = "-" if group[0].kind == "tiwm" else ":"
            name = group[0].table_label + (f" ({len(group)} seeds)" if len(group) > 1 else "")
            last = max(last, _plot_series(ade_ax, group, "val_ade_m", name, color, style))
            _plot_series(loss_ax, group, "train_loss", name, color, style)
        references = (g for g in planner_groups(records) if g[0].kind != "tiwm" and g[0].planner not in curves)
        for index, group in enumerate(references):
            ade = aggregate([mean_std((r.document or {}).get("metrics", {}).get("ade_m")) for r in group])
            if ade is not None and group[0].planner != "stationary":  # far above the others: it would squash them
                ade_ax.axhline(ade["mean"], linestyle=("--", ":", "-.")[index % 3],
                               color=_color(group[0].planner, index), linewidth=1.2,
                               label=f"{group[0].table_label} (eval ADE {ade['mean']:.3f} m)")
        if not trained:
            _no_history_note(loss_ax)
        ade_ax.set_ylabel("validation ADE (MAX protocol, m)")
        loss_ax.set_ylabel("training loss")
        return _finish(fig, (ade_ax, loss_ax), last, Path(path))


def select_long_run(records: Sequence[PlannerRecord], planner: str | None = None) -> list[PlannerRecord]:
    """The records (one per seed) Fig. 3 shows: `planner`'s, or the TIWM variant with the lowest final
    val ADE (mean over seeds), or, with no TIWM history, the planner with the longest history. [] if none.

    Raises:
        ConfigError: `planner` has no record with a history.
    """
    trained = trained_groups(records)
    if planner is not None:
        chosen = [g for g in trained if g[0].planner == planner]
        if not chosen:
            known = ", ".join(g[0].planner for g in trained) or "none"
            raise ConfigError(f"figure3 planner {planner!r}: no run with a training history (have: {known})")
        return chosen[0]
    def final_val_ade_m(group: list[PlannerRecord]) -> float:
        finals = [r.history[-1].get("val_ade_m") for r in group]
        return statistics.fmean(math.inf if v is None else float(v) for v in finals)

    tiwm = [g for g in trained if g[0].kind == "tiwm"]
    if tiwm:
        return min(tiwm, key=final_val_ade_m)  # ties: the first in Table I order
    return max(trained, key=lambda g: max(r.last_epoch for r in g), default=[])


def figure3(records: Sequence[PlannerRecord], path: str | Path, planner: str | None = None) -> Path:
    """Fig. 3: one planner's long run (`select_long_run`): val ADE and FDE, and training loss, vs epoch
    (log epoch axis beyond 50 epochs); the lowest val ADE is marked. Returns `path`."""
    import matplotlib.style

    group = select_long_run(records, planner)
    with matplotlib.style.context("default"):
        title = f"Training dynamics: {group[0].table_label}" if group else "Training dynamics"
        if len(group) > 1:
            title += f" (mean and min–max of {len(group)} seeds)"
        fig, val_ax, loss_ax = _new_figure(title, figure_footer(group))
        last = 0
        if group:
            last = _plot_series(val_ax, group, "val_ade_m", "val ADE (MAX)", "C0")
            _plot_series(val_ax, group, "val_fde_m", "val FDE (MAX)", "C1")
            epochs, mean, _, _ = _series(group, "val_ade_m")
            if epochs:
                best = min(range(len(epochs)), key=lambda i: (mean[i], epochs[i]))
                val_ax.plot([epochs[best]], [mean[best]], "v", color="k", markersize=6,
                            label=f"min ADE {mean[best]:.3f} m at epoch {epochs[best]}")
            _plot_series(loss_ax, group, "train_loss", "total", "C2")
            if any(line.get("train_intent_loss") is not None for r in group for line in r.history):
                _plot_series(loss_ax, group, "train_traj_loss", "trajectory", "C3", "--")
                _plot_series(loss_ax, group, "train_intent_loss", "intent", "C4", ":")
        else:
            _no_history_note(val_ax)
        val_ax.set_ylabel("validation error (m)")
        loss_ax.set_ylabel("training loss")
        return _finish(fig, (val_ax, loss_ax), last, Path(path))

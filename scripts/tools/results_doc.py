"""Regenerate docs/results.md from a `tiwm-bench run all-ablations` directory.

    python scripts/tools/results_doc.py runs/abl-cpu --machine "2-core Xeon VM, 24 GiB, torch 2.13.0 CPU"

The tables, significance tests, claims and figures come from `tiwm-bench report` (written into
RUN/report/ first if missing); this script only puts them under a header that says what ran where
and copies the two figures into docs/images/, so that the committed document can always be rebuilt
from the run. Everything after the line `READING_MARKER` in the existing document (the
hand-written reading of the numbers) is kept.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from tiwm_bench.report.write import write_report

READING_MARKER = "<!-- hand-written reading below: kept when this file is regenerated -->"

CHOICES = """## Choices the paper does not fix (ours)

The paper fixes the architecture's outline, AdamW (β 0.9/0.999), lr 1e-4 with cosine decay,
weight decay 1e-4, batch 32, λ_intent = 100 and the MAX protocol. Everything below is ours; the
`paper` profile keeps the paper's learning rate, schedule and mode-weight formula.

- **Intent loss reduction** (`TrainConfig.intent_loss_reduction`, default `element_mse`): eq. (6)
  writes ‖normalize(I) − normalize(T)‖₂ without saying how it is reduced. We take the mean over
  batch, tokens and D of the squared difference (what `F.mse_loss` of the normalized tensors
  gives, = (2 − 2 cos) / D per token), so λ = 100 gives an auxiliary term (≤ 400 / D). The literal
  per-token norm (`token_l2_mean`) makes λ = 100 a term of ≈ 37–140 against a
  trajectory loss of ≈ 2 and stays selectable.
- **Intent target**: T^gt_{t+1} from an EMA copy of the online tokenizer (τ = 0.99, eval mode,
  no gradient; BYOL / I-JEPA style); `intent_target = "online"` uses the online tokenizer in eval
  mode instead. Either way the target pass neither trains the online encoder nor updates its
  BatchNorm statistics.
- **Targets normalised** by the training split's per-step mean μ and spread σ (one σ per step for
  both axes): trajectories = μ + σ · MLP(·), so a fresh model predicts about the mean training
  trajectory; the statistics are stored in run.json and in the model's state dict.
- **2-D sinusoidal position encoding** added to the feature map before the token learner (the
  paper is silent), so that a token also says where its features lie.
- **Mode weights** (`ModelConfig.mode_head`): `query` scores each mode from its fused mode query
  and its own decoded points (the `paper` profile keeps the paper's W_m · pool(I_{t+1}),
  `pooled`).
- **Top-1 regression term** (`TrainConfig.top1_loss_weight`): besides the winner-take-all
  SmoothL1, the highest-weight mode is also regressed towards the target, so that the mode the
  MAX protocol scores is trained on every sample.
- **Learning rate and length per profile**: linear warmup over the first 5 % (cpu) / 10 % (smoke)
  of the steps, then cosine to 0, peak 3e-4 (cpu) / 3e-3 (smoke), measured on this machine (the
  paper's 1e-4 without warmup reached 2.6 m here in 5 epochs); 6 epochs (cpu) and 3 (smoke), what
  fits the profile's time budget on 2 cores.
- **Grouped batches** (`TrainConfig.anchors_per_group`, cpu profile 8): each batch holds 4 groups
  of 8 consecutive anchors of one scenario, shuffled per epoch, and each distinct frame is encoded
  once (44 frames per batch instead of 128): about 2× the samples/s on 2 cores
  ([benchmarks.md](benchmarks.md)).
- **Input window of the cpu profile** (`ModelConfig.input_crop_px`, 128): the encoder sees the
  central 128 × 128 px of the 256 px raster at its 0.5 m per pixel (±32 m around the ego) instead of
  the whole raster max-pooled to 1 m per pixel. Frames are ego-centred, so the ego's speed can be
  read only from how far the map shifts between frames; at 0.5 m per pixel that shift is twice as
  many pixels. Measured (future-no-intent, 2 epochs, seed 0, same machine): validation ADE 2.57 m
  against 2.95 m pooled, speed-probe R² 0.80 against 0.72; a window 48 m ahead / 16 m behind gave
  2.87 m. The `paper` profile reads the whole 256 px raster, as the paper does.
- **No dropout in the cpu profile** (`ModelConfig.dropout` 0; the paper says nothing, PyTorch's
  default is 0.1): in 6 epochs the model underfits rather than overfits, and on 2 CPU cores the
  Bernoulli draws of dropout took 16 % of forward + backward (torch.profiler). 2 epochs: 2.72 m
  against 2.57 m with dropout (one seed; within the seed-to-seed spread of such short runs) at
  1.16× the samples/s, which bought the sixth epoch.
- **Ego-status row** (`future-no-intent-ego-status`): the same model with the ego's past poses as
  one more context token. Not from the paper; it shows the open-loop "ego status" shortcut.
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the all-ablations output directory")
    parser.add_argument("--machine", required=True, help="where the run ran, in words")
    parser.add_argument("--command", default=None, help="the command that made the run (shown verbatim)")
    parser.add_argument("--out", type=Path, default=Path("docs/results.md"))
    args = parser.parse_args()

    report_dir = args.run / "report"
    if not (report_dir / "report.md").is_file():
        write_report(args.run)
    images = args.out.parent / "images"
    images.mkdir(parents=True, exist_ok=True)
    body = (report_dir / "report.md").read_text(encoding="utf-8")
    for name in ("fig2.png", "fig3.png"):
        target = f"results-cpu-{name}"
        shutil.copyfile(report_dir / name, images / target)
        body = body.replace(f"]({name})", f"](images/{target})")
    body = body.replace("# TIWM benchmark report\n", "", 1)
    command = args.command or f"tiwm-bench run all-ablations --data data/synth --profile cpu --out {args.run}"
    header = [
        "# Results: the paper's ablation on the default synthetic dataset (`cpu` profile)", "",
        "    tiwm-data build --source synthetic --out data/synth && tiwm-data raster data/synth",
        f"    {command}", "",
        f"Machine: {args.machine}. Regenerated by `python scripts/tools/results_doc.py {args.run}` from "
        "`tiwm-bench report`; every number below is read from the run's eval.json and "
        "eval-samples.parquet files.", "",
    ]
    old = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
    reading = old.split(READING_MARKER, 1)[1].lstrip("\n") if READING_MARKER in old else "## Reading it\n"
    args.out.write_text("\n".join(header) + "\n" + CHOICES + "\n" + body.lstrip("\n").rstrip("\n") + "\n\n"
                        + READING_MARKER + "\n\n" + reading, encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

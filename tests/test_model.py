"""TIWM model, losses, variants and profiles: shapes, the causal mask, closed-form losses, registries."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from tiwm_bench.model.config import ModelConfig
from tiwm_bench.model.inference import DeviceSettings, channels_last_frames, predict_loader
from tiwm_bench.model.inputs import history_features, position_encoding_2d, prepare_rasters
from tiwm_bench.model.losses import (
    INTENT_REDUCTIONS,
    PAPER_INTENT_LOSS_WEIGHT,
    TrajectoryLossConfig,
    best_mode_by_ade,
    ego_motion_loss,
    intent_loss,
    trajectory_loss,
)
from tiwm_bench.model.profiles import (
    PERFORMANCE_FIELDS,
    PRECISIONS,
    PROFILE_NAMES,
    PerformanceConfig,
    Profile,
    TrainConfig,
    get_profile,
)
from tiwm_bench.model.tiwm import TIWM, format_parameter_counts, parameter_counts
from tiwm_bench.model.tokens import causal_block_mask
from tiwm_bench.model.variants import PAPER_VARIANT_NAMES, VARIANT_NAMES, build_model, get_variant
from tiwm_data.core.errors import ConfigError

SMOKE = get_profile("smoke").model
PAPER_PARAMETERS = 14.2e6  # paper Table I


def random_frames(batch: int, frames: int, config: ModelConfig = SMOKE, seed: int = 0) -> torch.Tensor:
    """Binary uint8 rasters (batch, frames, C, S, S) converted with .float(), as the loader's."""
    generator = torch.Generator().manual_seed(seed)
    size = config.input_size_px
    raw = (torch.rand(batch, frames, config.in_channels, size, size, generator=generator) > 0.8).to(torch.uint8)
    return raw.float()


def smoke_model(variant: str = "future-no-intent", seed: int = 0) -> TIWM:
    torch.manual_seed(seed)
    return build_model(SMOKE, variant)


# -- shapes ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANT_NAMES)
def test_forward_shapes_for_every_variant(variant: str) -> None:
    model = smoke_model(variant)
    b, k, n, d = 3, SMOKE.num_modes, SMOKE.num_tokens, SMOKE.d_model
    out = model(random_frames(b, SMOKE.history_frames), torch.randn(b, SMOKE.history_frames, 3))
    assert out.trajectories.shape == (b, k, SMOKE.future_steps, 2)
    assert out.mode_logits.shape == (b, k)
    assert out.intent.shape == (b, n, d)
    assert out.belief.shape == (b, n, d)
    assert out.best_mode_trajectory().shape == (b, SMOKE.future_steps, 2)
    assert model.encode_frame_tokens(random_frames(b, 1)[:, 0]).shape == (b, n, d)


@pytest.mark.parametrize("variant", VARIANT_NAMES)
def test_every_parameter_trains_except_unused_queries(variant: str) -> None:
    """Backward through the variant's full loss reaches every parameter. In current-no-intent the
    future queries feed nothing the loss reads: they stay in the graph (so DDP needs no
    find_unused_parameters) but their gradient is exactly zero. The "query" mode head's last bias
    adds one constant to every mode's logit, which the softmax ignores: its gradient is zero up to
    rounding (exactly zero on some CPUs' kernels), so it is checked to be near zero instead."""
    spec = get_variant(variant)
    model = smoke_model(variant)
    frames = random_frames(4, SMOKE.history_frames + 1)
    out = model(frames[:, :-1], torch.randn(4, SMOKE.history_frames, 3))
    loss = trajectory_loss(out.trajectories, out.mode_logits, torch.randn(4, SMOKE.future_steps, 2)).total
    if spec.uses_intent_loss:
        target = model.encode_frame_tokens(frames[:, -1])
        loss = loss + intent_loss(out.intent, target, spec.intent_loss_weight)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())
    shift_invariant = "predictor.mode_head.2.bias" if SMOKE.mode_head == "query" else None
    zero = {name for name, p in model.named_parameters() if not p.grad.any() and name != shift_invariant}
    expected = {"intent_chain.future_queries"} if variant == "current-no-intent" else set()
    assert zero == expected
    if shift_invariant is not None:
        assert float(dict(model.named_parameters())[shift_invariant].grad.abs().max()) < 1e-6


@torch.no_grad()
def test_output_scale_multiplies_the_decoded_points() -> None:
    frames = random_frames(2, SMOKE.history_frames)
    outputs = []
    for scale_m in (1.0, 5.0):
        torch.manual_seed(3)
        config = dataclasses.replace(SMOKE, target_normalization=False, output_scale_m=scale_m)
        outputs.append(TIWM(config).eval()(frames))
    torch.testing.assert_close(outputs[1].trajectories, 5.0 * outputs[0].trajectories)
    torch.testing.assert_close(outputs[1].mode_logits, outputs[0].mode_logits)


def test_target_normalization_round_trip() -> None:
    """trajectories = mu + sigma * raw: set (mu, sigma), undo it, get the unnormalised output back."""
    frames = random_frames(2, SMOKE.history_frames)
    torch.manual_seed(3)
    model = TIWM(SMOKE).eval()
    assert SMOKE.target_normalization
    raw = model(frames)
    mean = torch.arange(SMOKE.future_steps * 2, dtype=torch.float32).reshape(-1, 2)
    std = torch.full((SMOKE.future_steps, 2), 2.5)
    model.set_normalization(mean, std)
    normalised = model(frames)
    torch.testing.assert_close(normalised.trajectories, mean + std * raw.trajectories)
    torch.testing.assert_close((normalised.trajectories - mean) / std, raw.trajectories)
    torch.testing.assert_close(model.target_std_xy_m, std)
    # the statistics travel in the state dict, so a loaded model plans the same
    reloaded = TIWM(SMOKE).eval()
    reloaded.load_state_dict(model.state_dict())
    torch.testing.assert_close(reloaded(frames).trajectories, normalised.trajectories)
    # a fresh model starts near the mean trajectory: |raw| is a small fraction of sigma
    assert raw.trajectories.abs().max() < 0.5


def test_position_encoding_is_distinct_per_cell() -> None:
    encoding = position_encoding_2d(16, 4, 4)
    assert encoding.shape == (16, 4, 4)
    cells = encoding.flatten(1).T  # (16 cells, 16 channels)
    assert torch.cdist(cells, cells).add(torch.eye(16) * 10).min() > 0.1
    # rows use the first half of the channels, columns the second
    assert torch.equal(encoding[:8, 1, 0], encoding[:8, 1, 3]) and torch.equal(encoding[8:, 0, 2], encoding[8:, 3, 2])


def test_forward_rejects_wrong_frames() -> None:
    model = smoke_model()
    with pytest.raises(ValueError, match="prepare_rasters"):
        model(random_frames(2, SMOKE.history_frames + 1))  # five frames, not four
    with pytest.raises(ValueError, match="float"):
        model(random_frames(2, SMOKE.history_frames).to(torch.uint8))


def test_prepare_rasters_crops_around_the_centre_then_pools() -> None:
    raw = torch.arange(8 * 8, dtype=torch.float32).reshape(1, 8, 8)
    assert torch.equal(prepare_rasters(raw, 4, crop_px=4), raw[:, 2:6, 2:6])
    assert torch.equal(prepare_rasters(raw, 2, crop_px=4), torch.tensor([[[27.0, 29.0], [43.0, 45.0]]]))
    assert torch.equal(prepare_rasters(raw, 4, crop_px=8), prepare_rasters(raw, 4))
    for crop in (5, 10):  # off-centre by half a pixel; larger than the raster
        with pytest.raises(ConfigError, match="cropped around the centre"):
            prepare_rasters(raw, 1, crop_px=crop)
    with pytest.raises(ConfigError, match="input_crop_px"):
        ModelConfig(input_size_px=128, input_crop_px=192)
    with pytest.raises(ConfigError, match="does not fit evenly"):
        Profile(name="x", description="", model=ModelConfig(input_size_px=64, input_crop_px=320))


def test_prepare_rasters_max_pools_and_keeps_thin_features() -> None:
    raw = torch.zeros(2, 5, 6, 256, 256, dtype=torch.uint8)
    raw[0, 0, 3, 10, 13] = 1  # one stop-line pixel: a stride would drop it, max-pooling keeps it
    out = prepare_rasters(raw, 64)
    assert out.dtype == torch.float32 and out.shape == (2, 5, 6, 64, 64)
    assert out[0, 0, 3, 10 // 4, 13 // 4] == 1.0 and out.sum() == 1.0
    assert prepare_rasters(raw, 256).shape == raw.shape
    with pytest.raises(ConfigError, match="multiple"):
        prepare_rasters(raw, 96)


@pytest.mark.parametrize("factor", [2, 4])
def test_prepare_rasters_equals_max_pool2d(factor: int) -> None:
    raw = (torch.rand(2, 3, 6, 32, 32, generator=torch.Generator().manual_seed(factor)) > 0.7).to(torch.uint8)
    expected = torch.nn.functional.max_pool2d(raw.float().flatten(0, 1), factor).reshape(2, 3, 6, 32 // factor, -1)
    assert torch.equal(prepare_rasters(raw, 32 // factor), expected)


# -- token learner and causal mask -----------------------------------------------------------------


def test_token_learner_weights_sum_to_one_over_hw() -> None:
    model = smoke_model().eval()
    features = model.projection(model.encoder(random_frames(3, 1)[:, 0]))
    weights = model.token_learner.attention_maps(features)
    h = SMOKE.feature_map_px
    assert weights.shape == (3, SMOKE.num_tokens, h * h)
    assert torch.all(weights >= 0)
    torch.testing.assert_close(weights.sum(dim=-1), torch.ones(3, SMOKE.num_tokens))
    # The tokens are those weights applied to the features: one token by hand.
    token = (weights[0, 2][:, None] * features[0].flatten(1).T).sum(dim=0)
    torch.testing.assert_close(model.token_learner(features)[0, 2], token)


def test_causal_block_mask_by_hand() -> None:
    mask = causal_block_mask(3, 2)  # slots [a a b b q q]
    blocked = torch.tensor([
        [0, 0, 1, 1, 1, 1],
        [0, 0, 1, 1, 1, 1],
        [0, 0, 0, 0, 1, 1],
        [0, 0, 0, 0, 1, 1],
        [0, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 0],
    ], dtype=torch.bool)
    assert torch.equal(mask, blocked)


@torch.no_grad()
def test_later_frame_never_changes_earlier_slots_and_queries_see_all() -> None:
    model = smoke_model().eval()  # eval: BatchNorm uses running stats, so samples stay independent
    frames = random_frames(2, SMOKE.history_frames)

    def slots(x: torch.Tensor) -> torch.Tensor:
        tokens = torch.stack([model.encode_frame_tokens(x[:, i]) for i in range(x.shape[1])], dim=1)
        return model.intent_chain(tokens)  # (B, F + 1, N, D)

    reference = slots(frames)
    last = SMOKE.history_frames - 1
    for changed in range(SMOKE.history_frames):
        perturbed = frames.clone()
        perturbed[:, changed] = 1.0 - perturbed[:, changed]
        out = slots(perturbed)
        for slot in range(SMOKE.history_frames + 1):
            same = torch.allclose(out[:, slot], reference[:, slot], atol=1e-6)
            # Slots before the changed frame must not move; its own slot, later ones and Q must.
            assert same == (slot < changed), (changed, slot)
    # forward's belief and intent are slots F-1 and F of the same chain.
    out = model(frames)
    torch.testing.assert_close(out.belief, reference[:, last])
    torch.testing.assert_close(out.intent, reference[:, last + 1])


@torch.no_grad()
def test_current_decoder_ignores_intent_future_decoder_reads_it() -> None:
    belief = torch.randn(2, SMOKE.num_tokens, SMOKE.d_model)
    intent_a, intent_b = torch.randn(2, 2, SMOKE.num_tokens, SMOKE.d_model)
    for variant, reads_intent in (("current-no-intent", False), ("future-no-intent", True)):
        predictor = smoke_model(variant).eval().predictor
        traj_a, logits_a = predictor(belief, intent_a)
        traj_b, logits_b = predictor(belief, intent_b)
        assert torch.allclose(traj_a, traj_b) != reads_intent
        assert torch.allclose(logits_a, logits_b) != reads_intent


# -- determinism and parameter counts ----------------------------------------------------------------


def test_deterministic_on_cpu_with_fixed_seed() -> None:
    def run() -> tuple[torch.Tensor, torch.Tensor]:
        model = smoke_model("future-intent", seed=7)  # train mode: dropout draws from the seed too
        torch.manual_seed(11)
        out = model(random_frames(4, SMOKE.history_frames))
        out.trajectories.sum().backward()
        return out.trajectories.detach(), model.encoder.stem[0].weight.grad.clone()

    (traj_1, grad_1), (traj_2, grad_2) = run(), run()
    assert torch.equal(traj_1, traj_2) and torch.equal(grad_1, grad_2)


def test_paper_profile_has_the_papers_parameter_count() -> None:
    profile = get_profile("paper")
    counts = {}
    for variant in PAPER_VARIANT_NAMES:  # Table I: the same 14.2 M for all four
        with torch.device("meta"):
            counts[variant] = parameter_counts(build_model(profile.model, variant))
    totals = {c["total"] for c in counts.values()}
    assert len(totals) == 1
    total = totals.pop()
    assert abs(total - PAPER_PARAMETERS) <= 0.02 * PAPER_PARAMETERS, total
    paper = counts["future-no-intent"]
    assert sum(v for k, v in paper.items() if k != "total") == total
    # ResNet-18 without its fc, 6 input channels: 11,176,512 - 3·64·7·7 + 6·64·7·7.
    assert paper["encoder"] == 11_185_920
    assert "14.276 M" in format_parameter_counts(paper)


# -- losses -------------------------------------------------------------------------------------------


def _modes_around(target: torch.Tensor, offsets_m: list[float], best: int) -> torch.Tensor:
    """(B, K, T, 2): mode k is the target shifted by offsets_m[k] along x; mode `best` exact."""
    modes = target[:, None].repeat(1, len(offsets_m), 1, 1)
    for k, offset in enumerate(offsets_m):
        modes[:, k, :, 0] += 0.0 if k == best else offset
    return modes


def test_trajectory_loss_perfect_best_mode_leaves_only_cross_entropy() -> None:
    target = torch.randn(3, 6, 2)
    modes = _modes_around(target, [5.0, -2.0, 0.0, 1.0, 3.0, 4.0], best=2)
    loss = trajectory_loss(modes, torch.zeros(3, 6), target, TrajectoryLossConfig(weight=2.0))
    assert torch.equal(loss.best_mode, torch.full((3,), 2))
    assert loss.regression.item() == 0.0
    assert loss.classification.item() == pytest.approx(math.log(6))  # uniform logits
    assert loss.total.item() == pytest.approx(2.0 * math.log(6))
    confident = torch.full((3, 6), -30.0)
    confident[:, 2] = 30.0
    assert trajectory_loss(modes, confident, target).total.item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize(
    "offset_m, expected",
    [(0.5, 0.5 * 0.5**2 / 2), (3.0, (3.0 - 0.5) / 2)],  # quadratic / linear branch, x only: mean over (x, y)
    ids=["quadratic-branch", "linear-branch"],
)
def test_trajectory_loss_smooth_l1_of_a_constant_offset(offset_m: float, expected: float) -> None:
    target = torch.zeros(2, 6, 2)
    modes = target[:, None].repeat(1, 2, 1, 1)
    modes[:, 0, :, 0] = offset_m
    modes[:, 1, :, 0] = offset_m + 10.0
    loss = trajectory_loss(modes, torch.zeros(2, 2), target)
    assert loss.regression.item() == pytest.approx(expected)


def test_best_mode_is_chosen_by_ade_not_fde() -> None:
    target = torch.zeros(1, 6, 2)
    modes = torch.zeros(1, 2, 6, 2)
    modes[0, 0, :, 0] = 1.0  # ADE 1, FDE 1
    modes[0, 1, -1, 0] = 3.0  # ADE 0.5, FDE 3
    assert best_mode_by_ade(modes, target).tolist() == [1]


def test_trajectory_loss_shape_errors() -> None:
    with pytest.raises(ValueError, match="target_xy_m"):
        trajectory_loss(torch.zeros(2, 6, 6, 2), torch.zeros(2, 6), torch.zeros(2, 6, 3))
    with pytest.raises(ValueError, match="mode_logits"):
        trajectory_loss(torch.zeros(2, 6, 6, 2), torch.zeros(2, 5), torch.zeros(2, 6, 2))


@pytest.mark.parametrize("reduction", INTENT_REDUCTIONS)
def test_intent_loss_closed_forms(reduction: str) -> None:
    d = 8
    # per-token loss for unit vectors with cosine c: (2 - 2c) / D or sqrt(2 - 2c)
    per_token = (lambda c: (2 - 2 * c) / d) if reduction == "element_mse" else (lambda c: math.sqrt(2 - 2 * c))
    intent = torch.randn(2, 4, d)
    assert intent_loss(intent, intent.clone(), reduction=reduction).item() == pytest.approx(0.0, abs=1e-5)
    assert intent_loss(intent, 3.0 * intent, reduction=reduction).item() == pytest.approx(0.0, abs=1e-5)  # scale-free
    e = torch.eye(d)
    unit_a, unit_b = e[0].expand(2, 4, d), e[1].expand(2, 4, d)
    assert intent_loss(unit_a, unit_b, reduction=reduction).item() == pytest.approx(
        per_token(0.0) * PAPER_INTENT_LOSS_WEIGHT, rel=1e-5)
    assert intent_loss(unit_a, -unit_a, weight=1.0, reduction=reduction).item() == pytest.approx(
        per_token(-1.0), rel=1e-5)
    # 60 degrees apart: cosine 0.5
    sixty = math.cos(math.pi / 3) * e[0] + math.sin(math.pi / 3) * e[1]
    assert intent_loss(sixty.expand(2, 4, d), unit_a, weight=1.0, reduction=reduction).item() == pytest.approx(
        per_token(0.5), rel=1e-5)
    # Mean over tokens: half the tokens orthogonal, half identical.
    half = unit_a.clone()
    half[:, :2] = unit_b[:, :2]
    assert intent_loss(half, unit_a, weight=1.0, reduction=reduction).item() == pytest.approx(
        per_token(0.0) / 2, rel=1e-5)


def test_intent_loss_default_is_auxiliary_at_the_papers_weight() -> None:
    # lambda = 100 at D = 256: orthogonal tokens cost 200 / 256, opposite ones 400 / 256
    e = torch.eye(256)
    assert intent_loss(e[0].expand(1, 16, 256), e[1].expand(1, 16, 256)).item() == pytest.approx(200 / 256, rel=1e-5)


def test_intent_loss_gradient_detach_and_finite_at_zero() -> None:
    intent = torch.randn(2, 4, 8, requires_grad=True)
    target = torch.randn(2, 4, 8, requires_grad=True)
    intent_loss(intent, target).backward()
    assert intent.grad is not None and target.grad is None
    for reduction in INTENT_REDUCTIONS:
        same = torch.randn(2, 4, 8, requires_grad=True)
        intent_loss(same, same.detach().clone(), reduction=reduction).backward()
        assert torch.isfinite(same.grad).all()
    with pytest.raises(ValueError, match="same"):
        intent_loss(torch.zeros(2, 4, 8), torch.zeros(2, 5, 8))
    with pytest.raises(ValueError, match="reduction"):
        intent_loss(torch.zeros(2, 4, 8), torch.zeros(2, 4, 8), reduction="sum")


def test_trajectory_loss_normalised_divides_the_error_by_the_step_spread() -> None:
    target = torch.zeros(1, 2, 2)
    modes = torch.tensor([[[[0.5, 0.0], [4.0, 0.0]]]])  # errors 0.5 m at step 1, 4 m at step 2
    std = torch.tensor([[0.5, 1.0], [4.0, 1.0]])
    loss = trajectory_loss(modes, torch.zeros(1, 1), target, target_std_xy_m=std)
    # normalised errors 1 and 1 (x), 0 and 0 (y): SmoothL1(beta 1) = 0.5 each, mean over 4 = 0.25
    assert loss.regression.item() == pytest.approx(0.25)
    with pytest.raises(ValueError, match="target_std_xy_m"):
        trajectory_loss(modes, torch.zeros(1, 1), target, target_std_xy_m=torch.ones(3, 2))


# -- registries and configs ------------------------------------------------------------------------


def test_variant_registry() -> None:
    assert PAPER_VARIANT_NAMES == ("current-no-intent", "current-intent", "future-no-intent", "future-intent")
    assert (*PAPER_VARIANT_NAMES, "future-no-intent-ego-status") == VARIANT_NAMES
    specs = {name: get_variant(name) for name in VARIANT_NAMES}
    assert [s.uses_intent_in_decoder for s in specs.values()] == [False, False, True, True, True]
    assert [s.intent_loss_weight for s in specs.values()] == [0.0, 100.0, 0.0, 100.0, 0.0]
    assert [s.uses_ego_status for s in specs.values()] == [False] * 4 + [True]
    assert "not in the paper" in specs["future-no-intent-ego-status"].table_label
    assert build_model(SMOKE, "future-no-intent-ego-status").ego_status is not None
    with pytest.raises(ConfigError) as error:
        get_variant("future-tokens")
    for name in VARIANT_NAMES:
        assert name in str(error.value)


def test_profile_registry_and_paper_hyperparameters() -> None:
    assert set(PROFILE_NAMES) == {"paper", "cpu", "smoke"}
    with pytest.raises(ConfigError) as error:
        get_profile("gpu")
    for name in PROFILE_NAMES:
        assert name in str(error.value)
    for name in PROFILE_NAMES:
        train = get_profile(name).train
        assert (train.batch_size, train.weight_decay) == (32, 1e-4)
        assert train.adam_betas == (0.9, 0.999) and train.lr_schedule == "cosine"
    # the paper's learning rate and schedule; the reduced profiles' peak rates are ours (docs/results.md)
    assert (get_profile("paper").train.learning_rate, get_profile("paper").train.warmup_fraction) == (1e-4, 0.0)
    assert get_profile("paper").model.mode_head == "pooled"
    paper = get_profile("paper")
    config = paper.model
    assert (config.d_model, config.num_tokens, config.num_heads, config.num_layers) == (256, 16, 8, 2)
    assert (config.encoder_widths, config.encoder_blocks, config.in_channels) == ((64, 128, 256, 512), (2, 2, 2, 2), 6)
    assert paper.input_size_px == 256 and paper.downsample_factor == 1
    cpu = get_profile("cpu")  # the central 128 px of the 256 px raster, not pooled: 0.5 m per pixel
    assert (cpu.model.input_crop_px, cpu.downsample_factor) == (128, 1)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"d_model": 30}, "num_heads"),
        ({"input_size_px": 100}, "multiple of the encoder stride"),
        ({"encoder_blocks": (2, 2)}, "one entry per stage"),
        ({"num_tokens": 0}, "num_tokens"),
        ({"dropout": 1.5}, "dropout"),
        ({"token_learner_kernel_px": 2}, "odd"),
        ({"output_scale_m": 0.0}, "output_scale_m"),
        ({"mode_head": "mlp"}, "mode_head"),
        ({"d_model": 34, "num_heads": 2, "feature_position_encoding": True}, "divisible by 4"),
        ({"target_normalization": 1}, "target_normalization"),
    ],
    ids=["heads", "stride", "stages", "tokens", "dropout", "kernel", "scale", "mode-head", "position", "norm"],
)
def test_model_config_validation(overrides: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ModelConfig(**overrides)


def test_train_config_validation() -> None:
    with pytest.raises(ConfigError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ConfigError, match="min_learning_rate"):
        TrainConfig(min_learning_rate=1.0)
    with pytest.raises(ConfigError, match="epochs"):
        TrainConfig(epochs=0)
    for overrides, message in (({"warmup_fraction": 1.0}, "warmup_fraction"), ({"intent_ema_decay": -0.1}, "decay"),
                               ({"intent_target": "frozen"}, "intent_target"),
                               ({"intent_loss_reduction": "sum"}, "intent_loss_reduction"),
                               ({"anchors_per_group": 0}, "anchors_per_group"),
                               ({"mode_label_temperature_m": 0.0}, "mode_label_temperature_m"),
                               ({"top1_loss_weight": -1.0}, "top1_loss_weight"),
                               ({"ego_motion_loss_weight": float("inf")}, "ego_motion_loss_weight")):
        with pytest.raises(ConfigError, match=message):
            TrainConfig(**overrides)


# -- device performance settings -------------------------------------------------------------------


def test_performance_config_validation_and_profile_defaults() -> None:
    assert PRECISIONS == ("fp32", "bf16")
    with pytest.raises(ConfigError, match=r"PerformanceConfig.precision: unknown precision 'fp16'; known: "
                                          r"\('fp32', 'bf16'\)"):
        PerformanceConfig(precision="fp16")
    for name in ("channels_last", "packed_transfer", "compile"):
        with pytest.raises(ConfigError, match=f"PerformanceConfig.{name}: must be a bool"):
            PerformanceConfig(**{name: 1})
    with pytest.raises(ConfigError, match="performance: must be a PerformanceConfig"):
        dataclasses.replace(get_profile("smoke"), performance={"precision": "bf16"})
    # the paper profile turns on what helps on a GPU; compile stays opt-in; the CPU profiles leave all off
    assert get_profile("paper").performance == PerformanceConfig(precision="bf16", channels_last=True,
                                                                 packed_transfer=True, compile=False)
    assert get_profile("cpu").performance == get_profile("smoke").performance == PerformanceConfig()


def test_performance_settings_resolve_to_off_on_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    everything = PerformanceConfig(precision="bf16", channels_last=True, packed_transfer=True, compile=True)
    cpu = DeviceSettings.resolve(everything, torch.device("cpu"))
    assert cpu == DeviceSettings(torch.device("cpu"), "fp32", False, False, False)
    with cpu.autocast():
        assert not torch.is_autocast_enabled("cpu")
    index = torch.arange(5)
    assert cpu.to_device(index) is index  # no copy on CPU
    # on CUDA every setting applies as configured; bf16 only where the GPU has it (resolving creates no tensor)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *args, **kwargs: True)
    cuda = torch.device("cuda")
    assert DeviceSettings.resolve(everything, cuda) == DeviceSettings(cuda, "bf16", True, True, True)
    assert DeviceSettings.resolve(PerformanceConfig(), cuda) == DeviceSettings(cuda)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *args, **kwargs: False)
    assert DeviceSettings.resolve(everything, cuda).precision == "fp32"
    assert DeviceSettings.resolve(everything, cuda, explicit={"precision"}).precision == "bf16"  # asked for


def test_explicit_performance_settings_apply_on_cpu_too() -> None:
    """Fields a user sets on purpose apply on any device; the others stay as a profile's would."""
    everything = PerformanceConfig(precision="bf16", channels_last=True, packed_transfer=True, compile=True)
    cpu = torch.device("cpu")
    only = DeviceSettings.resolve(everything, cpu, explicit={"channels_last"})
    assert only == DeviceSettings(cpu, channels_last=True)
    assert DeviceSettings.resolve(everything, cpu, explicit=PERFORMANCE_FIELDS) == DeviceSettings(
        cpu, "bf16", True, True, True)
    assert DeviceSettings.resolve(PerformanceConfig(), cpu, explicit=PERFORMANCE_FIELDS) == DeviceSettings(cpu)
    with pytest.raises(ConfigError, match=r"performance settings: unknown fp16; known: precision, channels_last"):
        DeviceSettings.resolve(everything, cpu, explicit={"fp16"})


def test_channels_last_frames_keep_values_and_make_flatten_a_channels_last_view() -> None:
    frames = torch.rand(3, 5, 6, 8, 8)
    out = channels_last_frames(frames)
    assert torch.equal(out, frames) and out.stride()[2] == 1
    flat = out.flatten(0, 1)
    assert flat.data_ptr() == out.data_ptr() and flat.is_contiguous(memory_format=torch.channels_last)
    four = channels_last_frames(frames[0])
    assert torch.equal(four, frames[0]) and four.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("crop_px, input_size_px", [(None, 64), (None, 256), (128, 128), (128, 32)])
def test_device_frames_are_the_same_whatever_the_transfer_and_layout(crop_px: int | None, input_size_px: int) -> None:
    """Packed transfer + unpack and channels-last give exactly the frames of the plain path
    (run on CPU here, with the settings forced on), for picked positions and for slices."""
    generator = torch.Generator().manual_seed(input_size_px)
    raw = (torch.rand(4, 5, 6, 256, 256, generator=generator) > 0.7).to(torch.uint8)
    packed = torch.from_numpy(np.packbits(raw.numpy(), axis=-1))
    plain, cpu = DeviceSettings(torch.device("cpu")), torch.device("cpu")
    positions = torch.tensor([7, 0, 19, 3, 3])
    for pick in (None, positions, (slice(None), slice(None, -1))):
        flat = pick is positions
        expected = plain.frames(raw.flatten(0, 1) if flat else raw, input_size_px, crop_px, pick=pick)
        assert expected.dtype == torch.float32
        for settings in (DeviceSettings(cpu, packed=True), DeviceSettings(cpu, packed=True, channels_last=True),
                         DeviceSettings(cpu, channels_last=True)):
            source = packed if settings.packed else raw
            got = settings.frames(source.flatten(0, 1) if flat else source, input_size_px, crop_px, pick=pick)
            assert got.dtype == torch.float32 and torch.equal(got, expected), settings


def test_bf16_autocast_forward_keeps_float32_weights_and_outputs_close() -> None:
    """The autocast path run on CPU (where training never enables it): the model runs under bf16
    autocast (attention masks, BatchNorm, token softmax), the weights stay float32 and the outputs,
    cast back to float32 as the training step does, are near the float32 ones."""
    model = smoke_model("future-intent").eval().requires_grad_(False)
    frames, poses = random_frames(2, SMOKE.history_frames), torch.randn(2, SMOKE.history_frames, 3)
    reference = model(frames, poses)
    bf16 = DeviceSettings(torch.device("cpu"), precision="bf16")
    with bf16.autocast():
        assert torch.is_autocast_enabled("cpu")
        out = model(frames, poses)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    for name in ("trajectories", "mode_logits", "intent", "belief"):
        value, expected = getattr(out, name).float(), getattr(reference, name)
        assert torch.isfinite(value).all() and value.shape == expected.shape, name
        assert torch.allclose(value, expected, rtol=0.1, atol=0.1 * float(expected.abs().max())), name


# -- the ego-motion head (not in the paper) ---------------------------------------------------------


def test_ego_motion_loss_closed_form_and_target_detached() -> None:
    predicted = torch.tensor([[1.0, 2.0], [0.0, -1.0]], requires_grad=True)
    target = torch.tensor([[0.0, 0.0], [0.0, 1.0]], requires_grad=True)
    loss = ego_motion_loss(predicted, target, weight=2.0)
    assert loss.item() == pytest.approx(2.0 * (1 + 4 + 0 + 4) / 4)
    loss.backward()
    assert target.grad is None and torch.allclose(predicted.grad, 2.0 * 2 * (predicted - target).detach() / 4)
    with pytest.raises(ValueError, match="expected the same"):
        ego_motion_loss(predicted, target[:1])


def test_ego_motion_head_reads_the_belief_and_never_the_plan() -> None:
    config = dataclasses.replace(SMOKE, ego_motion_head=True)
    torch.manual_seed(0)
    model = TIWM(config).eval()
    poses = torch.tensor([[[-3.0, 0.1, 0.02], [-2.0, 0.05, 0.01], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    mean, std = history_features(poses)[0], torch.full((12,), 2.0)
    model.set_normalization(torch.zeros(6, 2), torch.ones(6, 2), mean, std)
    assert torch.equal(model.ego_motion.z_scored(poses), torch.zeros(1, 12))  # (f - mean) / std
    frames = random_frames(1, 4, config)
    with torch.no_grad():
        out = model(frames)
        assert model.ego_motion(out.belief).shape == (1, 12)
        for p in model.ego_motion.parameters():  # training-only: its weights do not move the plan
            p.add_(1.0)
        again = model(frames)
    assert torch.equal(out.trajectories, again.trajectories) and torch.equal(out.mode_logits, again.mode_logits)
    assert TIWM(SMOKE).ego_motion is None
    with pytest.raises(ValueError, match="ego feature statistics"):
        model.set_normalization(torch.zeros(6, 2), torch.ones(6, 2))


def test_ego_motion_head_and_weight_go_together() -> None:
    smoke = get_profile("smoke")
    with pytest.raises(ConfigError, match="on together"):
        dataclasses.replace(smoke, model=dataclasses.replace(smoke.model, ego_motion_head=True))
    with pytest.raises(ConfigError, match="on together"):
        dataclasses.replace(smoke, train=dataclasses.replace(smoke.train, ego_motion_loss_weight=1.0))
    both = dataclasses.replace(smoke, model=dataclasses.replace(smoke.model, ego_motion_head=True),
                               train=dataclasses.replace(smoke.train, ego_motion_loss_weight=1.0))
    assert both.model.ego_motion_head and both.train.ego_motion_loss_weight == 1.0


def test_raster_motion_token_reads_the_map_of_the_last_two_frames_only() -> None:
    config = dataclasses.replace(SMOKE, motion_token=True)
    torch.manual_seed(0)
    model = TIWM(config).eval()
    frames = random_frames(2, 4, config)
    with torch.no_grad():
        token = model.motion(frames[:, -2], frames[:, -1])
        assert token.shape == (2, config.d_model)
        moved = frames.clone()
        moved[:, :, :2] = 1.0 - moved[:, :, :2]  # ego and agents: not read
        moved[:, :2] = 0.0  # the older history frames: not read
        assert torch.equal(model.motion(moved[:, -2], moved[:, -1]), token)
        shifted = frames.clone()
        shifted[:, -1, 2:] = torch.roll(frames[:, -1, 2:], 3, dims=-2)  # the map moved between t - 0.5 s and t
        assert not torch.allclose(model.motion(shifted[:, -2], shifted[:, -1]), token)
        plan = model(frames)
        model.motion.out.bias.add_(1.0)  # the token reaches the plan
        assert not torch.allclose(model(frames).trajectories, plan.trajectories)
    assert TIWM(SMOKE).motion is None
    with pytest.raises(ConfigError, match="in_channels 6"):
        ModelConfig(in_channels=4, motion_token=True)


@pytest.mark.parametrize("variant", ["current-no-intent", "future-intent"])
def test_the_frame_after_t_never_reaches_the_model_at_evaluation(variant: str) -> None:
    # a sample's last raster is the intent loss's target (t + 0.5 s: under "anchor" history it is also
    # the only one that shows where the ego will be); predictions must not change whatever it holds
    profile = get_profile("smoke")
    torch.manual_seed(0)
    model = build_model(profile.model, variant)
    generator = torch.Generator().manual_seed(1)
    rasters = (torch.rand(3, 5, 6, 256, 256, generator=generator) < 0.1).to(torch.uint8)
    history = torch.randn(3, 4, 3, generator=generator)

    def batches(future: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        changed = rasters.clone()
        changed[:, -1] = future
        return [{"rasters": changed, "history_poses": history, "target_poses": torch.zeros(3, 6, 3),
                 "index": torch.arange(3)}]

    device = torch.device("cpu")
    empty = predict_loader(model, batches(torch.zeros(3, 6, 256, 256, dtype=torch.uint8)), profile.input_size_px,
                           device, with_tokens=True)
    full = predict_loader(model, batches(torch.ones(3, 6, 256, 256, dtype=torch.uint8)), profile.input_size_px,
                          device, with_tokens=True)
    np.testing.assert_array_equal(empty.modes_xy_m, full.modes_xy_m)
    np.testing.assert_array_equal(empty.mode_weights, full.mode_weights)
    assert empty.belief_tokens is not None and full.belief_tokens is not None
    np.testing.assert_array_equal(empty.belief_tokens, full.belief_tokens)

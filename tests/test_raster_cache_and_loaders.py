"""Raster cache, PyTorch Dataset and pictures, on a small synthetic dataset built once."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import StopAfterFirst
from torch.utils.data import DataLoader, DistributedSampler

from tiwm_data.build.builder import build_dataset
from tiwm_data.commands.validate import validate_dataset
from tiwm_data.core.errors import ConfigError, DatasetError, OutputDirError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.samples import SampleSpec
from tiwm_data.raster.cache import build_raster_cache
from tiwm_data.raster.cache_format import cache_path, cached_views, decode_frames, encode_frame, open_raster_cache
from tiwm_data.raster.config import RasterConfig
from tiwm_data.raster.loader import RasterSampleDataset
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.source import SyntheticSource

TIWM6 = RasterConfig()
SMALL4 = RasterConfig(layout="nuplan4", size_px=64)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 10 scenarios: log 0 (8, train) and log 1 cut to 2 (val), as two parts so the loaders cross parts
    out = tmp_path_factory.mktemp("loaders") / "synth"
    config = SyntheticConfig(num_scenarios=10, seed=5, logs_per_part=1, val_every_n_logs=2)
    build_dataset(SyntheticSource(config), out, executor="sequential", progress=False)
    build_raster_cache(out, TIWM6, executor="sequential", progress=False)
    return out


def test_cached_frames_cover_every_sample_frame() -> None:
    frames, views = cached_views(241, SampleSpec(), TIWM6)
    assert frames.tolist() == list(range(0, 200, 10))  # frames t-1.5 ... t and t+0.5 of anchors 30 ... 180
    assert views.tolist() == frames.tolist()  # each in its own ego frame
    assert cached_views(20, SampleSpec(), TIWM6)[0].size == 0  # too short for any sample


def test_anchor_caches_add_each_history_frame_in_each_anchors_frame() -> None:
    frames, views = cached_views(241, SampleSpec(), RasterConfig(history_frame="anchor"))
    pairs = set(zip(frames.tolist(), views.tolist(), strict=True))
    # in their own frame: each anchor t (30 ... 180) and the frame at t + 0.5 s (up to 190); every
    # anchor's history frames t-1.5, t-1.0, t-0.5 only in the anchor's frame: 16 x 3 more
    own = {(f, f) for f in range(30, 200, 10)}
    assert {pair for pair in pairs if pair[0] == pair[1]} == own and len(pairs - own) == 16 * 3
    assert all(view - frame in (10, 20, 30) and view in range(30, 190, 10) for frame, view in pairs - own)


@pytest.mark.parametrize("config", [TIWM6, SMALL4], ids=["tiwm6", "nuplan4"])
def test_frame_encoding_is_lossless(config: RasterConfig) -> None:
    rng = np.random.default_rng(0)
    if config.layout == "tiwm6":
        frame = (rng.random(config.shape) < 0.1).astype(np.uint8)
        encoding = "packbits"
    else:
        frame = rng.choice(np.array([0.0, 0.5, 1.0], np.float32), size=config.shape)
        encoding = "halves"
    decoded = decode_frames([encode_frame(frame, encoding)], encoding, config.shape)[0]
    assert decoded.dtype == frame.dtype and np.array_equal(decoded, frame)


def test_cache_layout_manifest_and_resume(dataset_dir: Path) -> None:
    root = cache_path(dataset_dir, TIWM6)
    assert root.name == f"tiwm6-{TIWM6.config_hash()[:12]}"
    manifest = json.loads((root / "cache.json").read_text())
    assert manifest["dataset_content_hash"] == open_dataset(dataset_dir).content_hash
    assert manifest["frame_shape"] == [6, 256, 256] and manifest["encoding"] == "packbits"
    assert sum(p["num_rows"] for p in manifest["parts"]) == 10 * 20
    reference = {p.name: p.read_bytes() for p in root.glob("part-*.parquet")}
    # an interrupted run (Ctrl-C after the first part), plus a stray temp file
    with pytest.raises(KeyboardInterrupt):
        build_raster_cache(dataset_dir, TIWM6, executor=StopAfterFirst(), progress=False, overwrite=True)
    assert not (root / "cache.json").exists() and not (root / "part-00001.parquet").exists()
    (root / ".part-00001.parquet.tmp-123").write_bytes(b"junk")
    result = build_raster_cache(dataset_dir, TIWM6, executor="sequential", progress=False)
    assert (result.parts_built, result.parts_reused) == (1, 1)
    assert {p.name: p.read_bytes() for p in root.glob("part-*.parquet")} == reference
    assert not list(root.glob(".*")) and not (root / "_parts").exists()
    again = build_raster_cache(dataset_dir, TIWM6, executor="sequential", progress=False)
    assert again.parts_built == 0
    report = validate_dataset(dataset_dir)
    assert report.ok and report.raster_caches == [root.name]


def test_damaged_or_stale_cache_is_reported(dataset_dir: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset_dir, copy)
    part = cache_path(copy, TIWM6) / "part-00000.parquet"
    part.write_bytes(part.read_bytes()[:-100])
    problems = validate_dataset(copy).problems
    assert any("part-00000.parquet" in p and "raster cache" in p for p in problems)
    manifest = cache_path(copy, TIWM6) / "cache.json"
    document = json.loads(manifest.read_text())
    document["dataset_content_hash"] = "0" * 64
    manifest.write_text(json.dumps(document))
    with pytest.raises(DatasetError, match="stale"):
        open_raster_cache(open_dataset(copy), TIWM6)
    with pytest.raises(OutputDirError, match="--overwrite"):
        build_raster_cache(copy, TIWM6, executor="sequential", progress=False)
    rebuilt = build_raster_cache(copy, TIWM6, executor="sequential", progress=False, overwrite=True)
    assert rebuilt.parts_built == 2 and validate_dataset(copy).ok


def test_items_have_documented_shapes_and_targets(dataset_dir: Path) -> None:
    ds = RasterSampleDataset(dataset_dir, split="train")
    assert ds.source == "cache" and len(ds) == 8 * 16
    item = ds[3]
    assert item["rasters"].shape == (5, 6, 256, 256) and item["rasters"].dtype == torch.uint8
    assert set(torch.unique(item["rasters"]).tolist()) <= {0.0, 1.0}
    assert item["history_poses"].shape == (4, 3) and item["target_poses"].shape == (6, 3)
    assert torch.all(item["history_poses"][-1] == 0)  # the pose at t is the origin of the ego frame
    assert ds.input_frames(0).tolist() == [0, 10, 20, 30, 40]
    assert ds[0]["rasters"][:, 0].sum() > 0  # the ego is drawn in every frame
    val = RasterSampleDataset(dataset_dir, split="val")
    assert len(val) == 2 * 16


def test_cache_and_on_the_fly_give_identical_arrays(dataset_dir: Path) -> None:
    cached = RasterSampleDataset(dataset_dir, split="all", source="cache")
    fly = RasterSampleDataset(dataset_dir, split="all", source="onthefly")
    for index in (0, 17, 100, len(cached) - 1):
        assert torch.equal(cached[index]["rasters"], fly[index]["rasters"])
        assert torch.equal(cached[index]["target_poses"], fly[index]["target_poses"])


def test_anchor_history_from_its_cache_and_on_the_fly(dataset_dir: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "synth"
    shutil.copytree(dataset_dir, copy)
    anchor_config = RasterConfig(history_frame="anchor")
    built = build_raster_cache(copy, anchor_config, executor="sequential", progress=False)
    assert built.path.name == f"tiwm6-{anchor_config.config_hash()[:12]}" != cache_path(copy, TIWM6).name
    cached = RasterSampleDataset(copy, split="all", config=anchor_config, source="cache")
    fly = RasterSampleDataset(copy, split="all", config=anchor_config, source="onthefly")
    own = RasterSampleDataset(copy, split="all", source="cache")
    assert cached.input_views(0).tolist() == [30, 30, 30, 30, 40] and own.input_views(0).tolist() == [0, 10, 20, 30, 40]
    moved = 0
    for index in (0, 17, 100, len(cached) - 1):
        rasters = cached[index]["rasters"]
        assert torch.equal(rasters, fly[index]["rasters"])
        # the frame at t and the intent target at t + 0.5 s are the own frames; the history is other
        # than its own frames where the ego moved, with the map standing still
        assert torch.equal(rasters[3:], own[index]["rasters"][3:])
        if float(cached[index]["history_poses"][0, :2].norm()) > 1.0:
            assert not torch.equal(rasters[0], own[index]["rasters"][0])
            moved += 1
        np.testing.assert_array_equal(rasters[:3, 2:], rasters[3:4, 2:].expand(3, -1, -1, -1))
    assert moved >= 2
    with pytest.raises(DatasetError, match="field sample_spec"):
        open_raster_cache(open_dataset(copy), anchor_config, SampleSpec(history_frames=3))
    assert validate_dataset(copy).ok


def test_on_the_fly_nuplan4_is_channels_first(dataset_dir: Path) -> None:
    ds = RasterSampleDataset(dataset_dir, split="all", config=SMALL4)
    assert ds.source == "onthefly"  # no cache was built for this config
    assert ds[0]["rasters"].shape == (5, 4, 64, 64)
    with pytest.raises(DatasetError, match="tiwm-data raster"):
        RasterSampleDataset(dataset_dir, config=SMALL4, source="cache")


def test_bad_arguments(dataset_dir: Path) -> None:
    with pytest.raises(ConfigError, match="split"):
        RasterSampleDataset(dataset_dir, split="test")
    with pytest.raises(ConfigError, match="source"):
        RasterSampleDataset(dataset_dir, source="disk")
    with pytest.raises(IndexError):
        RasterSampleDataset(dataset_dir)[10_000]


def test_dataloader_workers_and_distributed_sampler(dataset_dir: Path) -> None:
    ds = RasterSampleDataset(dataset_dir, split="train")
    serial = [b["index"] for b in DataLoader(ds, batch_size=16, num_workers=0)]
    parallel = [b["index"] for b in DataLoader(ds, batch_size=16, num_workers=2)]
    assert all(torch.equal(a, b) for a, b in zip(serial, parallel, strict=True))
    batch = next(iter(DataLoader(ds, batch_size=4, num_workers=2)))
    assert torch.equal(batch["rasters"][1], ds[1]["rasters"])
    seen = []
    for rank in range(2):
        sampler = DistributedSampler(ds, num_replicas=2, rank=rank, shuffle=True, seed=3)
        seen.append({int(i) for b in DataLoader(ds, batch_size=8, sampler=sampler) for i in b["index"]})
    assert not seen[0] & seen[1] and seen[0] | seen[1] == set(range(len(ds)))


def test_pictures(dataset_dir: Path, tmp_path: Path) -> None:
    from tiwm_data.cli import main

    sid = open_dataset(dataset_dir).read_table("scenarios")["scenario_id"][0].as_py()
    frame_png, strip_png = tmp_path / "frame.png", tmp_path / "strip.png"
    assert main(["show", str(dataset_dir), "--scenario", sid, "--frame", "100", "--out", str(frame_png)]) == 0
    assert main(["show", str(dataset_dir), "--scenario", sid, "--frame", "100", "--strip",
                 "--out", str(strip_png)]) == 0
    for png in (frame_png, strip_png):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["show", str(dataset_dir), "--scenario", sid, "--frame", "5", "--strip", "--out",
                 str(tmp_path / "bad.png")]) == 2
    assert not (tmp_path / "bad.png").exists()


def test_packed_rasters_unpack_to_the_same_bits(dataset_dir: Path) -> None:
    from tiwm_data.raster.loader import unpack_rasters

    full = RasterSampleDataset(dataset_dir, split="all")
    for source in ("cache", "onthefly"):
        packed = RasterSampleDataset(dataset_dir, split="all", source=source, packed=True)
        item = packed[21]["rasters"]
        assert item.shape == (5, 6, 256, 32) and item.dtype == torch.uint8
        assert torch.equal(unpack_rasters(item), full[21]["rasters"])
    with pytest.raises(ConfigError, match="packed"):
        RasterSampleDataset(dataset_dir, config=SMALL4, packed=True)


@pytest.mark.parametrize("shape", [(1, 1, 8), (3, 5, 7, 24), (2, 6, 9, 40), (5, 6, 17, 264), (4, 6, 256, 256)],
                         ids=lambda shape: "x".join(map(str, shape)))
def test_unpack_rasters_is_numpy_unpackbits_for_random_bits(shape: tuple[int, ...]) -> None:
    """Random bit patterns (and the all-0 / all-1 bytes), odd channel / row counts and odd byte
    widths: unpacking gives exactly the bits numpy.packbits packed, as uint8 and as float."""
    from tiwm_data.raster.loader import unpack_rasters

    rng = np.random.default_rng(sum(shape))
    bits = (rng.random(shape) < rng.uniform(0.05, 0.95)).astype(np.uint8)
    bits[..., :8] = 1  # an all-ones byte
    bits.reshape(-1, shape[-1])[0] = 0  # an all-zero row
    packed = torch.from_numpy(np.packbits(bits, axis=-1))
    assert packed.shape == (*shape[:-1], shape[-1] // 8)
    unpacked = unpack_rasters(packed)
    assert unpacked.dtype == torch.uint8 and unpacked.shape == shape
    assert torch.equal(unpacked, torch.from_numpy(bits))
    assert torch.equal(unpacked.float(), torch.from_numpy(bits.astype(np.float32)))
    assert torch.equal(unpack_rasters(packed[..., ::2]), torch.from_numpy(np.unpackbits(packed.numpy()[..., ::2],
                                                                                          axis=-1)))  # strided input


def test_packed_batches_unpack_to_the_unpacked_and_float_batches(dataset_dir: Path) -> None:
    """Whole DataLoader batches, as training ships them: packed, then unpacked, equal the uint8
    batches and (as float) the float_rasters batches."""
    from tiwm_data.raster.loader import unpack_rasters

    loaders = [DataLoader(RasterSampleDataset(dataset_dir, split="all", **options), batch_size=7)
               for options in ({"packed": True}, {}, {"float_rasters": True})]
    for packed, plain, floats in zip(*loaders, strict=True):
        assert packed["rasters"].shape[-1] * 8 == plain["rasters"].shape[-1] == 256
        unpacked = unpack_rasters(packed["rasters"])
        assert torch.equal(unpacked, plain["rasters"]) and torch.equal(unpacked.float(), floats["rasters"])
        assert torch.equal(packed["index"], plain["index"])
    with pytest.raises(ConfigError, match="multiple of 8"):  # a width the bits cannot be packed along exactly
        RasterSampleDataset(dataset_dir, config=RasterConfig(size_px=20), source="onthefly", packed=True)


def test_float_rasters_on_request(dataset_dir: Path) -> None:
    ds = RasterSampleDataset(dataset_dir, split="all", float_rasters=True)
    item = ds[2]["rasters"]
    assert item.dtype == torch.float32
    assert torch.equal(item, RasterSampleDataset(dataset_dir, split="all")[2]["rasters"].float())


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["raster", "{ds}", "--layout", "tiwm7"], "invalid choice: 'tiwm7'"),
        (["raster", "{ds}", "--size", "3"], "size_px: must lie in [16, 4096]"),
        (["raster", "{ds}", "--resolution", "0"], "resolution_m_per_px"),
        (["raster", "{missing}"], "no such dataset directory"),
        (["show", "{ds}", "--scenario", "nope", "--frame", "1"], "no scenario 'nope'"),
        (["show", "{ds}", "--scenario", "{sid}", "--frame", "999"], "frame: needs frames 999..999"),
    ],
    ids=["layout", "size", "resolution", "missing", "scenario", "frame"],
)
def test_raster_and_show_bad_inputs(dataset_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    argv: list[str], expected: str) -> None:
    from factories import assert_one_line_error, run_cli

    from tiwm_data.cli import main

    sid = open_dataset(dataset_dir).read_table("scenarios")["scenario_id"][0].as_py()
    argv = [a.format(ds=dataset_dir, missing=tmp_path / "missing", sid=sid) for a in argv]
    code, _, err = run_cli(main, capsys, *argv, *(["--out", str(tmp_path / "x.png")] if argv[0] == "show" else []))
    assert_one_line_error(code, err, "tiwm-data", expected)
    assert not (tmp_path / "x.png").exists()

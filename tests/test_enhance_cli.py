"""``lvio enhance`` / ``lvio enhance-bench`` / the ``enhance`` benchmark, end to end."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from lvio.enhance.synth import darken
from lvio.tools.bench import BenchContext

from lvio.cli import main


def _frames(n: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (120, 200)).astype(np.uint8), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    return [darken(np.roll(base, 2 * k, axis=1), gain=0.02, seed=k) for k in range(n)]


def test_enhance_file_and_folder(tmp_path, capsys):
    frames = _frames()
    src = tmp_path / "in"
    src.mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(src / f"{k:03d}.png"), f)
    assert main(["enhance", str(src / "000.png"), str(tmp_path / "one.png"), "--method", "clahe"]) == 0
    assert cv2.imread(str(tmp_path / "one.png"), 0).shape == frames[0].shape
    out = tmp_path / "out"
    assert main(["enhance", str(src), str(out), "--set", "gamma.target=0.5"]) == 0
    written = sorted(p.name for p in out.glob("*.png"))
    assert written == [f"{k:03d}.png" for k in range(4)]
    img = cv2.imread(str(out / "002.png"), 0)
    assert img.mean() > 4 * frames[2].mean()
    assert "target: 0.5" in (out / "enhance_config.yaml").read_text()
    stills = tmp_path / "stills"
    assert main(["enhance", str(src), str(stills), "--stills"]) == 0
    from lvio.enhance.pipeline import enhance

    assert np.array_equal(cv2.imread(str(stills / "003.png"), 0), enhance(frames[3]))  # no state from 000-002


def test_enhance_errors_are_one_line(tmp_path, capsys):
    cv2.imwrite(str(tmp_path / "a.png"), _frames(1)[0])
    assert main(["enhance", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--method", "magic"]) == 1
    err = capsys.readouterr().err
    assert "unknown enhancement method" in err and "choose from" in err and len(err.strip().splitlines()) == 1
    assert main(["enhance", str(tmp_path / "missing.png"), str(tmp_path / "b.png")]) == 1
    assert main(["enhance", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--set", "gamma.nope=1"]) == 1


def test_enhance_bag_roundtrip(tmp_path):
    pytest.importorskip("lvio.datasets.bag_writer")
    from lvio.datasets.bag_writer import write_bag
    from lvio.datasets.open import open_dataset

    from lvio.records import Image, ImuBatch

    frames = _frames(3)
    imu = ImuBatch(np.array([0.0, 0.005]), np.zeros((2, 3)), np.tile([0.0, 0.0, 9.81], (2, 1)))
    msgs = [imu] + [Image(0.01 + 0.1 * k, f, "mono8") for k, f in enumerate(frames)]
    src = write_bag(tmp_path / "in.bag", msgs, fmt="bag", image_format="png")
    assert main(["enhance", str(src), str(tmp_path / "out.bag")]) == 0
    imgs = [m for m in open_dataset(tmp_path / "out.bag").read() if isinstance(m, Image)]
    assert len(imgs) == 3
    assert [round(m.stamp, 6) for m in imgs] == [round(0.01 + 0.1 * k, 6) for k in range(3)]
    assert imgs[1].array.mean() > 4 * frames[1].mean()


def test_enhance_bench_on_a_sequence_folder(tmp_path):
    src = tmp_path / "seq"
    src.mkdir()
    for k, f in enumerate(_frames(4)):
        cv2.imwrite(str(src / f"{k:03d}.png"), f)
    out = tmp_path / "bench"
    assert main(["enhance-bench", "--sequence", str(src), "--methods", "raw,clahe,default", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    seq = res["sequences"]["seq"]["methods"]
    assert set(seq) == {"raw", "clahe", "default"} and seq["default"]["n"] == 3
    assert seq["default"]["verified"] <= seq["default"]["extracted"]
    assert len(res["sequences"]["seq"]["md5"]) == 32  # input fingerprint: tells input changes from nondeterminism
    text = (out / "report.md").read_text()
    assert "| default |" in text and "points/frame" in text and res["sequences"]["seq"]["md5"][:12] in text
    assert cv2.imread(str(out / "montage.png")) is not None
    assert (out / "config.yaml").exists()


def test_enhance_benchmark_measures_ratio_against_clahe(tmp_path):
    from lvio.tools import bench_enhance

    ms = {m.name: m for m in bench_enhance.run(BenchContext(workdir=tmp_path, quick=True))}
    assert ms["default_ms"].peer == "clahe_cv_ms" and len(ms["default_ms"].samples) == 30
    assert 0 < ms["clahe_cv_ms"].median < ms["default_ms"].median * 10
    assert bench_enhance.synth_frame().shape == (720, 1280)


@pytest.mark.slow
def test_enhance_bench_lol_ordering(tmp_path, shared):
    """The issue's targets on the 19 real LOL pairs (one protocol: sRGB, full image, no GT-mean)."""
    pairs = shared("lol_train20")
    out = tmp_path / "lol"
    assert main(["enhance-bench", "--pairs", str(pairs), "--out", str(out)]) == 0
    r = json.loads((out / "results.json").read_text())["pairs"]["lol_train20"]["methods"]
    d = r["default"]
    for base in ("raw", "he", "msr", "dehaze", "agcwd", "clahe"):
        assert d["psnr_db"] > r[base]["psnr_db"], base
        assert d["delta_e"] < r[base]["delta_e"], base
    for base in ("raw", "clahe", "agcwd", "gamma", "gamma2d"):  # gamma alone: the default's stage, and 2-D
        assert d["verified"] > r[base]["verified"], base
    assert d["psnr_db"] >= 18.0 and d["ssim"] >= 0.55
    assert cv2.imread(str(out / "montage.png")).shape[0] > 200

"""The render kernel is the definition of every rendered byte: golden sha256s of small renders,
rays and J_geo clouds, for every camera model and both splat methods, for every build variant
this CPU runs, and under every torch CPU capability (ATEN_CPU_CAPABILITY).

A machine or a change that renders other bytes fails here, loudly.  A change that means to
change the bytes updates GOLDEN (print it with ``python tests/test_render_bytes.py``) and says so
in its commit message; shards made before it are rebuilt (the render stage's version).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_render import FISH_SRC, SYNTH_TARGETS  # noqa: E402

#: sha256 (first 16 hex digits) of each fixture's bytes; see the module docstring.
GOLDEN = {
    'rays/pinhole': '1c327f04aac43ac9',
    'render/pinhole/paper': '3a81e20027796492',
    'render/pinhole/nearest': '1795f24e54a88e56',
    'rays/pinhole_distorted': '7d4a483885be0d38',
    'render/pinhole_distorted/paper': 'ece2c23640e4949b',
    'render/pinhole_distorted/nearest': '6f31c91a3325523b',
    'rays/kannala_brandt': '545db3571d7dfaa1',
    'render/kannala_brandt/paper': '75875b845b37b8c8',
    'render/kannala_brandt/nearest': '644f1dab755db7bd',
    'rays/kannala_brandt_lens': '8c87bb6c2c4943b4',
    'render/kannala_brandt_lens/paper': '7f585da9228cb883',
    'render/kannala_brandt_lens/nearest': '955b4b01749b8851',
    'rays/dual_fisheye': '84d0f6b5f85dbd43',
    'render/dual_fisheye/paper': '3edb69b9f34f4cb9',
    'render/dual_fisheye/nearest': '74d00afa0f825137',
    'rays/ucm': '70066e69ef7d3a4e',
    'render/ucm/paper': 'e61e2e36dbcd0257',
    'render/ucm/nearest': '488d1db802bb87bd',
    'rays/eucm': '7270620dbe328fc1',
    'render/eucm/paper': 'ea70cfe25787c7e0',
    'render/eucm/nearest': 'b5c2ddc0d14240d9',
    'rays/double_sphere': '6dff0780de5b5b55',
    'render/double_sphere/paper': '5b735931bb54bf87',
    'render/double_sphere/nearest': '055f8f1bdee5f92e',
    'rays/equirectangular': '919e9f955875fc61',
    'render/equirectangular/paper': '702d8eb96795f059',
    'render/equirectangular/nearest': '9a383cf917025ad5',
    'rays/learned': 'd5e29cf05a1495cc',
    'render/learned/paper': 'db754d1e9e92fb4e',
    'render/learned/nearest': '101628bf4d23979a',
    'dual_src/render/dual_fisheye/paper': '788a836dfae069bd',
    'dual_src/render/dual_fisheye/nearest': 'dfe5405715058980',
    'dual_src/render/pinhole/paper': '418bd2f25b12dce4',
    'dual_src/render/pinhole/nearest': '2f52bf8f6575d760',
    'clouds/fish_src': 'a4ed7930d4bc17a8',
    'clouds/dual_src': '450a663685c20849',
}


def _inputs(B: int = 3, H: int = FISH_SRC["height"], W: int = FISH_SRC["width"]):
    """Depth and colours built from integers and one PCG64 stream (no transcendental function:
    the inputs are the same bits on every CPU): two surfaces, sky (NaN), zero, negative and
    infinite depth, a column stranded between the surfaces."""
    rng = np.random.default_rng(7)
    u = np.arange(W, dtype=np.float32)[None, None, :]
    tri = np.abs((u % 10) - 5).astype(np.float32) * np.float32(0.06)  # a ridged wall
    d = (np.float32(1.5) + np.float32(2.5) * (u > W * 0.6) + tri
         + np.float32(0.05) * rng.random((B, H, W), dtype=np.float32)).astype(np.float32)
    d[:, : H // 5] = np.nan
    d[:, H // 2, W // 3] = 0.0
    d[:, H // 2 + 1, W // 3] = -1.0
    d[:, :, int(W * 0.6)] = 2.7
    d[1:, 5:9, 3:7] = np.inf
    rgb = rng.integers(0, 256, (B, H, W, 3), dtype=np.uint8)
    return d, rgb


def _h(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def digests(variant: str | None = None) -> dict[str, str]:
    """The fixtures' digests with one build variant of the kernel (None: the best this CPU runs)."""
    import torch

    from exaug.pipeline import splat_kernel
    from exaug.pipeline.backproject import SKY_DEPTH, jgeo_cloud, robot_points
    from exaug.pipeline.cameras import Camera
    from exaug.pipeline.splat import _vis_factor
    from exaug.pipeline.viewsynth import target_lenses

    out = {}
    src = Camera.from_manifest(FISH_SRC)
    depth, rgb = _inputs()
    for name, manifest in SYNTH_TARGETS.items():
        cam = Camera.from_manifest(manifest)
        # this camera as a source: its rays (every model unprojects)
        out[f"rays/{name}"] = _h(*splat_kernel.rays_cpu(cam, variant))
        lenses = target_lenses(cam)
        for method in ("paper", "nearest"):
            im, v = splat_kernel.synth_cpu(depth, rgb, src, lenses, cam.height, cam.width, method == "paper", True, 8,
                                           2, 3, _vis_factor(0.2), sky_depth=SKY_DEPTH if method == "paper" else None,
                                           variant=variant)
            out[f"render/{name}/{method}"] = _h(im, v)
    # a dual-fisheye source (GS with both lenses): each lens back-projects along its own axis
    dual = Camera.from_manifest(SYNTH_TARGETS["dual_fisheye"])
    ddepth, drgb = _inputs(H=dual.height, W=dual.width)
    for name in DUAL_SOURCE_TARGETS:
        cam = Camera.from_manifest(SYNTH_TARGETS[name])
        for method in ("paper", "nearest"):
            im, v = splat_kernel.synth_cpu(ddepth, drgb, dual, target_lenses(cam), cam.height, cam.width,
                                           method == "paper", True, 8, 2, 3, _vis_factor(0.2),
                                           sky_depth=SKY_DEPTH if method == "paper" else None, variant=variant)
            out[f"dual_src/render/{name}/{method}"] = _h(im, v)
    if variant is None:  # the clouds stage's work (torch and numpy on the kernel's rays)
        for key, cam, d in (("clouds/fish_src", src, depth), ("clouds/dual_src", dual, ddepth)):
            pts, valid = robot_points(torch.from_numpy(np.nan_to_num(d, nan=2.0, posinf=2.0)), cam)
            out[key] = _h(*[a for p, w in jgeo_cloud(pts, valid, 3.0) for a in (p, w)])
    return out


#: Targets of the dual-fisheye source fixtures: the spherical target (GS into the Vizbot's
#: camera) and a forward pinhole.
DUAL_SOURCE_TARGETS = ("dual_fisheye", "pinhole")


def _check(got: dict[str, str], where: str) -> None:
    bad = {k: (got.get(k), v) for k, v in GOLDEN.items() if got.get(k) != v}
    assert not bad, (f"{where}: {len(bad)} of {len(GOLDEN)} fixtures render other bytes than the definition "
                     f"(got, golden): {bad}")


@pytest.mark.usefixtures("render_kernel")
def test_the_golden_fixtures_cover_every_camera_model_and_both_methods():
    from exaug.pipeline.cameras import MODELS

    models = {m["model"] for m in SYNTH_TARGETS.values()}
    assert models == set(MODELS)
    assert {k for k in GOLDEN if k.startswith("render/")} == {f"render/{n}/{m}" for n in SYNTH_TARGETS
                                                              for m in ("paper", "nearest")}


@pytest.mark.usefixtures("render_kernel")
def test_every_build_variant_this_cpu_runs_gives_the_golden_bytes():
    from exaug.pipeline import splat_kernel

    for variant in splat_kernel.cpu_variants():
        got = digests(variant)
        _check({**got, **{k: v for k, v in GOLDEN.items() if k.startswith("clouds/")}}, f"build variant {variant}")
    _check(digests(), "the loaded kernel")


@pytest.mark.usefixtures("render_kernel")
@pytest.mark.parametrize("capability", ["default", "avx2"])
def test_torchs_cpu_capability_does_not_change_a_byte(capability):
    # torch's kernels differ by capability (its rounding); nothing rendered may depend on them
    env = dict(os.environ, ATEN_CPU_CAPABILITY=capability)
    r = subprocess.run([sys.executable, __file__, "--json"], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    _check(json.loads(r.stdout.strip().splitlines()[-1]), f"ATEN_CPU_CAPABILITY={capability}")


@pytest.mark.usefixtures("render_kernel")
def test_the_kernels_elementary_functions_are_accurate():
    from exaug.pipeline import splat_kernel

    x = np.linspace(-20.0, 20.0, 200001)
    y = np.linspace(-7.0, 9.0, 200001)[::-1].copy()
    s, c, a = splat_kernel.elementary(x, y)
    assert np.abs(s - np.sin(x)).max() < 4e-16 and np.abs(c - np.cos(x)).max() < 4e-16
    assert np.abs(a - np.arctan2(y, x)).max() < 1e-15
    zeros = np.array([0.0, -0.0, 0.0, -0.0])
    _, _, a0 = splat_kernel.elementary(np.array([1.0, 1.0, -1.0, -1.0]), zeros)
    assert np.array_equal(np.signbit(a0), np.signbit(np.arctan2(zeros, [1.0, 1.0, -1.0, -1.0])))


def test_a_compiler_that_fails_is_reported_with_its_message(tmp_path, monkeypatch):
    from exaug.pipeline import splat_kernel

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CC", "/bin/false")
    with pytest.raises(splat_kernel.KernelBuildError, match="/bin/false"):
        splat_kernel.build("portable")
    broken = tmp_path / "broken.c"
    broken.write_text("int f(void) { return 1 }\n")
    monkeypatch.setenv("CC", "gcc")
    monkeypatch.setattr(splat_kernel, "SOURCE", broken)
    with pytest.raises(splat_kernel.KernelBuildError, match="expected"):  # gcc's own words
        splat_kernel.build("portable")


def test_the_kernel_compiles_without_a_warning(tmp_path):
    from exaug.pipeline import splat_kernel

    cc = splat_kernel._compiler()
    for variant, (flags, _) in splat_kernel.VARIANTS.items():
        r = subprocess.run([cc, *splat_kernel.BASE_FLAGS, *flags, str(splat_kernel.SOURCE), "-o",
                            str(tmp_path / f"{variant}.so"), "-lm"], capture_output=True, text=True)
        assert r.returncode == 0 and not r.stderr.strip(), (variant, r.stderr)


if __name__ == "__main__":
    got = digests()
    if "--json" in sys.argv:
        print(json.dumps(got))
    else:
        print("GOLDEN = {")
        for k, v in got.items():
            print(f"    {k!r}: {v!r},")
        print("}")

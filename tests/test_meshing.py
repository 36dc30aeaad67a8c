"""Clouds to meshes (pdmcli/geometry/meshing.py) and ``pdm mesh`` (stages/mesh.py).

Reference numbers (measured, 5000 samples each side, two-sided mean nearest-neighbour distance "CD"):
the floor of CD between two independent uniform samples of the unit sphere is 0.0500; the Poisson mesh of 512 /
2048 sphere points scores 0.0514 / 0.0503, the same mesh with its cap z > 0.8 cut away (10 % of the area) 0.071.
So "CD < floor + 0.004" passes a good mesh and fails one with a hole. Volume of the unit ball: 4/3 pi = 4.18879.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("open3d", exc_type=ImportError)  # installed but unloadable (no libusb): skipped too
trimesh = pytest.importorskip("trimesh")

from scipy.spatial import cKDTree  # noqa: E402

from pdmcli.errors import DataError, UserError  # noqa: E402
from pdmcli.geometry.meshing import (MeshResult, mean_spacing, mesh_from_cloud, poisson_depth,  # noqa: E402
                                     sample_mesh_surface, write_mesh)

M = 5000  # surface samples per side of a CD
BALL_VOLUME = 4.0 / 3.0 * math.pi


def sphere(n: int, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def cd(a: np.ndarray, b: np.ndarray) -> float:
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


@pytest.fixture(scope="module")
def poisson_spheres() -> dict[int, MeshResult]:
    return {n: mesh_from_cloud(sphere(n), "poisson") for n in (512, 2048)}


# ------------------------------------------------------------------------------------------------ poisson
@pytest.mark.parametrize("n", [512, 2048])
def test_poisson_sphere_is_watertight_finite_and_on_the_sphere(poisson_spheres, n):
    r = poisson_spheres[n]
    assert r.method == "poisson" and r.n_points == n and r.trimmed == 0  # a closed cloud loses nothing
    assert len(r.faces) > 0 and np.isfinite(r.vertices).all()
    assert r.watertight and r.to_trimesh().is_watertight  # our edge count agrees with trimesh's
    # Outward faces (normals oriented outwards) give a positive volume near the ball's 4/3 pi.
    assert r.to_trimesh().volume == pytest.approx(BALL_VOLUME, rel=0.015)
    s = sample_mesh_surface(r, M, 0)
    radial = np.abs(np.linalg.norm(s, axis=1) - 1.0).mean()
    assert radial < (0.01 if n == 512 else 0.002)  # measured 0.0040 / 0.0006
    g = sphere(M, 1)
    floor = cd(sphere(M, 2), g)
    assert floor == pytest.approx(0.050, abs=0.002)
    assert cd(s, g) < floor + 0.004


def test_the_cd_bound_fails_a_mesh_with_a_hole(poisson_spheres):
    """The twin of the test above: the same mesh minus its cap z > 0.8 breaks the bound it passes."""
    tm = poisson_spheres[2048].to_trimesh()
    holed = trimesh.Trimesh(tm.vertices, tm.faces[tm.triangles_center[:, 2] < 0.8], process=False)
    g = sphere(M, 1)
    assert not holed.is_watertight
    assert cd(sample_mesh_surface(holed, M, 0), g) > cd(sphere(M, 2), g) + 0.004


def test_defaults_scale_with_the_cloud():
    p = sphere(512)
    assert mean_spacing(10 * p) == pytest.approx(10 * mean_spacing(p))
    assert poisson_depth(p) == poisson_depth(10 * p) == 5  # 1.1 * 2 / 0.079 = 28 cells -> 2^5
    assert poisson_depth(sphere(4096)) == 7                 # 1.1 * 2 / 0.027 = 80 cells -> 2^7
    a, b = mesh_from_cloud(p, "poisson"), mesh_from_cloud(10 * p, "poisson")
    assert b.to_trimesh().volume / a.to_trimesh().volume == pytest.approx(1000.0, rel=0.01)


def test_poisson_cube_is_watertight_with_unit_volume():
    cube = trimesh.creation.box((1, 1, 1))
    from pdmcli.geometry.pointcloud import sample_mesh

    r = mesh_from_cloud(sample_mesh(cube, 2048, 0), "poisson")
    assert r.watertight and r.to_trimesh().volume == pytest.approx(1.0, abs=0.02)  # measured 1.004
    g = sample_mesh(cube, M, 1)
    assert cd(sample_mesh_surface(r, M, 0), g) < cd(sample_mesh(cube, M, 2), g) + 0.005  # 0.0373 vs 0.0348


def test_trimming_removes_what_poisson_invents_for_an_open_cloud():
    p = sphere(2048)
    p = p[p[:, 2] > 0]  # a hemisphere: Poisson closes it with a cap up to 18 spacings from any point
    h = mean_spacing(p)
    untrimmed = mesh_from_cloud(p, "poisson", trim=0)
    trimmed = mesh_from_cloud(p, "poisson")
    far = lambda r: cKDTree(p).query(r.vertices)[0].max() / h  # noqa: E731
    assert untrimmed.trimmed == 0 and far(untrimmed) > 12
    assert trimmed.trimmed > 0 and far(trimmed) <= 6.0 and not trimmed.watertight


def test_density_quantile_opens_a_closed_surface():
    """Why it is off by default: it always drops that share of the vertices, even from a closed sphere."""
    r = mesh_from_cloud(sphere(512), "poisson", density_quantile=0.02)
    assert r.trimmed > 0 and not r.watertight


# ------------------------------------------------------------------------------------------------ others
@pytest.mark.parametrize("method", ["ball-pivoting", "alpha"])
def test_interpolating_methods_on_the_sphere(method):
    p = sphere(2048)
    r = mesh_from_cloud(p, method, **({"alpha": "watertight"} if method == "alpha" else {}))
    assert len(r.faces) > 0 and np.isfinite(r.vertices).all()
    # Both only connect input points: every vertex is one (qhull moves alpha's by ~1e-8), and every face a chord,
    # inside the unit ball.
    assert cKDTree(p).query(r.vertices)[0].max() < 1e-6
    s = sample_mesh_surface(r, M, 0)
    assert np.linalg.norm(s, axis=1).max() <= 1.0 + 1e-6
    # Chords sag by ~ (edge length)^2: measured 0.0020 at 2048 points (0.0078 at 512, 4x for 4x the spacing^2).
    assert np.abs(np.linalg.norm(s, axis=1) - 1.0).mean() < 0.004
    g = sphere(M, 1)
    assert cd(s, g) < cd(sphere(M, 2), g) + 0.004
    if method == "alpha":  # "watertight": the smallest watertight alpha; the sphere needs alpha ~ its radius
        assert r.watertight and r.params["alpha"] > 1.0


@pytest.mark.parametrize("method,factor,options", [("poisson", 3.0, {}), ("ball-pivoting", 1.6, {}),
                                                   ("alpha", 1.6, {"alpha": "watertight"}), ("alpha", 2.0, {})])
def test_synthetic_chair(method, factor, options):
    """A procedural chair (thin legs and slats), a clean even sample: CD to its true surface within ``factor`` x
    the floor of two true-surface samples (floor 0.0153; measured Poisson 0.038, which rounds thin parts, ball
    pivoting and the watertight alpha 0.021, the default alpha of 2 h 0.029: on a clean sample it leaves holes
    the watertight one fills, on the hazy clouds of a reconstruction it is the best, docs/meshing.md)."""
    from pdmcli.data.synth.shapes import make_object
    from pdmcli.geometry.pointcloud import sample_mesh

    chair = make_object("chair", np.random.default_rng(0))
    r = mesh_from_cloud(sample_mesh(chair, 2048, 0), method, **options)
    g = sample_mesh(chair, M, 1)
    floor = cd(sample_mesh(chair, M, 2), g)
    assert len(r.faces) > 0 and np.isfinite(r.vertices).all()
    assert cd(sample_mesh_surface(r, M, 0), g) < factor * floor


# ------------------------------------------------------------------------------------------------ bad clouds
def _line(n=50):
    return np.outer(np.arange(n, dtype=float), [1.0, 2.0, 3.0])


def _plane(n=300):
    p = np.random.default_rng(0).random((n, 3))
    p[:, 2] = 0.0
    return p


@pytest.mark.parametrize("points,method,needle", [
    (sphere(9), "poisson", "9 distinct points"),
    (np.repeat(sphere(5), 20, axis=0), "poisson", "5 distinct points"),      # 100 rows, 5 distinct
    (np.vstack([sphere(100), [[np.nan, 0, 0]]]), "poisson", "NaN"),
    (_line(), "poisson", "on a line"),
    (_line(), "ball-pivoting", "on a line"),
    (_plane(), "poisson", "in a plane"),
    (_plane(), "alpha", "in a plane"),
    (np.zeros((20, 2)), "poisson", "shape (20, 2)"),
])
def test_degenerate_clouds_are_one_line_errors(points, method, needle):
    with pytest.raises(DataError) as err:
        mesh_from_cloud(points, method)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg and ";" in msg  # names the problem, then the fix


def test_a_flat_patch_meshes_with_ball_pivoting():
    r = mesh_from_cloud(_plane(), "ball-pivoting")
    assert len(r.faces) > 100 and np.abs(r.vertices[:, 2]).max() == 0.0


def test_without_open3d_it_is_one_line(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    with pytest.raises(UserError, match=r"needs open3d.*pip install"):
        mesh_from_cloud(sphere(100), "poisson")


def test_importing_the_module_loads_neither_open3d_nor_trimesh():
    import subprocess
    import sys

    code = ("import sys, pdmcli.geometry.meshing, pdmcli.stages.mesh; "
            "print('open3d' in sys.modules, 'trimesh' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120).stdout.split() == ["False", "False"]


def test_programming_errors_are_value_errors():
    with pytest.raises(ValueError, match="method"):
        mesh_from_cloud(sphere(100), "marching-cubes")
    with pytest.raises(ValueError, match="alpha"):
        mesh_from_cloud(sphere(100), "alpha", alpha=-1.0)


# ------------------------------------------------------------------------------------------------ I/O
@pytest.fixture(scope="module")
def small_mesh() -> MeshResult:
    return mesh_from_cloud(sphere(512), "ball-pivoting")


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_write_mesh_round_trip(small_mesh, tmp_path, suffix):
    path = tmp_path / f"m{suffix}"
    write_mesh(path, small_mesh)
    back = trimesh.load(str(path), force="mesh")
    assert len(back.faces) == len(small_mesh.faces)
    assert back.area == pytest.approx(small_mesh.area, rel=1e-5)  # float32 in the files
    assert [p.name for p in tmp_path.iterdir()] == [path.name]      # no temporary file left


def test_write_mesh_refuses_another_suffix(small_mesh, tmp_path):
    with pytest.raises(UserError, match=r"\.stl"):
        write_mesh(tmp_path / "m.stl", small_mesh)
    assert not any(tmp_path.iterdir())


def test_sample_mesh_surface_is_the_project_sampler(small_mesh):
    from pdmcli.data.meshes import sample_surface

    a = sample_mesh_surface(small_mesh, 300, 7)
    assert a.shape == (300, 3) and a.dtype == np.float64
    assert np.array_equal(a, sample_surface(small_mesh.to_trimesh(), 300, 7))
    assert np.array_equal(a, sample_mesh_surface(small_mesh.to_trimesh(), 300, 7))
    assert not np.array_equal(a, sample_mesh_surface(small_mesh, 300, 8))


# ------------------------------------------------------------------------------------------------ pdm mesh
@pytest.fixture
def cloud_ply(tmp_path):
    from pdmcli.geometry.pointcloud import read_cloud, write_ply

    path = tmp_path / "in" / "sphere.ply"
    write_ply(path, sphere(1000))
    return path, read_cloud(path)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_cli_round_trip(cloud_ply, tmp_path, suffix, capsys):
    from pdmcli.cli import run_cli

    path, pts = cloud_ply
    out = tmp_path / "out" / f"mesh{suffix}"
    assert run_cli(["mesh", str(path), "--out", str(out), "--method", "ball-pivoting"]) == 0
    expected = mesh_from_cloud(pts, "ball-pivoting")   # the CLI writes exactly the library's result
    back = trimesh.load(str(out), force="mesh")
    assert len(back.faces) == len(expected.faces)
    assert back.area == pytest.approx(expected.area, rel=1e-5)
    assert f"{len(expected.faces)} faces" in capsys.readouterr().out


def test_cli_default_alpha_and_points(tmp_path):
    """The default method (alpha at 2 h) on a smooth sphere falls back to the closed shape; --points 800 meshed
    the 800 farthest points (the library's mesh of exactly those)."""
    from pdmcli.cli import run_cli

    path = tmp_path / "big.npy"
    np.save(path, sphere(3000))
    assert run_cli(["mesh", str(path), "--points", "800"]) == 0
    out = tmp_path / "big.mesh.ply"  # the default --out
    back = trimesh.load(str(out), force="mesh", process=False)
    assert back.is_watertight and back.volume == pytest.approx(BALL_VOLUME, rel=0.03)
    assert len(back.faces) == len(mesh_from_cloud(_fps(sphere(3000), 800)).faces)
    assert run_cli(["mesh", str(path), "--points", "800", "--method", "poisson", "--out", str(tmp_path / "p.ply")]) == 0
    poisson = trimesh.load(str(tmp_path / "p.ply"), force="mesh", process=False)
    assert poisson.is_watertight and poisson.volume == pytest.approx(BALL_VOLUME, rel=0.02)


def _fps(points, k):
    import torch

    from pdmcli.ops.fps import farthest_point_sample

    pts = points.astype(np.float32)
    return pts[farthest_point_sample(torch.from_numpy(pts)[None], k)[0].numpy()]


@pytest.mark.parametrize("case", ["missing", "text", "nan", "line", "suffix", "out_dir", "out_under_file",
                                  "method", "radius"])
def test_cli_bad_input_is_one_line_exit_2(cloud_ply, tmp_path, case, capsys):
    from pdmcli.cli import run_cli

    path, _ = cloud_ply
    out = tmp_path / "out" / "m.ply"
    extra: list[str] = []
    if case == "missing":
        path = tmp_path / "nope.ply"
    elif case == "text":
        path = tmp_path / "notes.ply"
        path.write_text("not a ply")
    elif case == "nan":
        path = tmp_path / "nan.npy"
        np.save(path, np.vstack([sphere(100), [[0, np.nan, 0]]]))
    elif case == "line":
        path = tmp_path / "line.npy"
        np.save(path, _line())
    elif case == "suffix":
        out = tmp_path / "out" / "m.stl"
    elif case == "out_dir":
        out = tmp_path / "out"
        out.mkdir()
    elif case == "out_under_file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "m.ply"
    elif case == "method":
        extra = ["--method", "marching-cubes"]
    elif case == "radius":
        extra = ["--method", "ball-pivoting", "--radius", "0.1,-2"]
    capsys.readouterr()
    code = run_cli(["mesh", str(path), "--out", str(out), *extra])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), lines
    assert "Traceback" not in err
    assert not out.is_file()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.slow  # the installed console script in a subprocess
def test_cli_exit_code_2_through_the_console_script(tmp_path, pdm_exe):
    import subprocess

    bad = tmp_path / "line.npy"
    np.save(bad, _line())
    r = subprocess.run(pdm_exe + ["mesh", str(bad), "--out", str(tmp_path / "m.ply")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "on a line" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m.ply").exists()


def test_pdm_mesh_uses_the_library_default_method():
    from pdmcli.geometry.meshing import DEFAULT_METHOD
    from pdmcli.stages.mesh import DEFAULT_METHOD as CLI_DEFAULT

    assert CLI_DEFAULT == DEFAULT_METHOD == "alpha"


def test_a_cloud_of_any_size_meshes_as_its_scaled_copy():
    """Meshing is done in a unit frame: a cloud scaled by 2**k gives exactly the mesh scaled by 2**k (k = 100:
    coordinates near 1e30, where open3d's Poisson octree overflowed), for every method."""
    p = sphere(512)
    for method in ("poisson", "ball-pivoting", "alpha"):
        base = mesh_from_cloud(p, method)
        big = mesh_from_cloud(p * 2.0 ** 100, method)
        assert np.array_equal(big.faces, base.faces), method
        assert np.allclose(big.vertices / 2.0 ** 100, base.vertices, rtol=0, atol=1e-9), method


def test_a_mesh_surface_is_sampled_as_the_mesh_loaders_sample_it():
    """``sample_mesh_surface`` and the dataset loaders' ``sample_surface`` draw the same points, bit for bit: one
    sampler (the float32 draw of ``sample_mesh``, widened), from a MeshResult or a trimesh alike."""
    from pdmcli.data.meshes import sample_surface

    box = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    got = sample_mesh_surface(box, 300, 7)
    assert got.dtype == np.float64 and np.array_equal(got, sample_surface(box, 300, 7))
    r = mesh_from_cloud(sphere(2000), method="alpha")
    assert np.array_equal(sample_mesh_surface(r, 200, 3), sample_surface(r.to_trimesh(), 200, 3))
    assert not np.array_equal(got, sample_mesh_surface(box, 300, 8))

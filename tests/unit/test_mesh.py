"""The Poisson surface (wm_core.reconstruction.mesh): known surfaces come back, orientation comes from
the normals, trimming stops the surface where the points end, the point budget holds, options and
one-view inputs are refused, and the mesh files round-trip through the result folder."""

import json

import numpy as np
import pytest
import trimesh

from wm_core.cli import build_parser
from wm_core.contract import Request
from wm_core.outdir import previous_result_problem
from wm_core.reconstruction import Reconstruction, ResultError
from wm_core.reconstruction.mesh import (MeshError, MeshOptions, depth_grid_quads, depth_meshes, estimated_normals,
                                         poisson_mesh, reconstruction_mesh, voxel_average)
from wm_core.reconstruction.result import write_outputs

RNG = np.random.default_rng(0)


def sphere(n, rng=RNG):
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p, p.copy()


def colour_of(xyz):
    """A smooth colour field, so that a vertex's colour is known from where it is."""
    return np.round(np.clip(0.5 + 0.5 * np.asarray(xyz), 0, 1) * 255).astype(np.uint8)


def cube(n, rng=RNG):
    """n points and outward normals on the surface of [-1, 1]^3."""
    face, uv = rng.integers(0, 6, n), rng.uniform(-1, 1, (n, 2))
    axis, sign = face // 2, np.where(face % 2, 1.0, -1.0)
    p, normals = np.zeros((n, 3)), np.zeros((n, 3))
    for a in range(3):
        m, (u, v) = axis == a, [b for b in range(3) if b != a]
        p[m, a], p[m, u], p[m, v], normals[m, a] = sign[m], uv[m, 0], uv[m, 1], sign[m]
    return p, normals


def cube_distance(v):
    q = np.abs(v) - 1
    return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))


def closed(mesh):
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def test_a_sphere_comes_back_watertight_outward_and_coloured():
    p, n = sphere(4000)
    mesh, trimmed = poisson_mesh(p, n, colour_of(p), depth=6, trim=0)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert trimmed == 0 and np.abs(radius - 1).max() < 0.01  # finest cell 2.2 / 64 = 0.034
    surface = closed(mesh)
    assert surface.is_watertight and surface.euler_number == 2
    assert surface.volume == pytest.approx(4 / 3 * np.pi, rel=0.01)  # positive: faces wound outwards
    assert np.abs(mesh.colors.astype(int) - colour_of(mesh.vertices)).max() <= 12  # Poisson blurs over ~2 cells


def test_a_cube_comes_back_with_rounded_corners_only():
    p, n = cube(8000)
    mesh, _ = poisson_mesh(p, n, colour_of(p), depth=6, trim=0)
    d = cube_distance(mesh.vertices)
    assert d.mean() < 0.01 and np.percentile(d, 95) < 0.03 and d.max() < 0.1
    assert closed(mesh).is_watertight and closed(mesh).volume == pytest.approx(8, rel=0.03)


def test_trimming_ends_the_surface_where_the_points_end():
    p, n = sphere(4000)
    top = p[:, 2] > 0  # a dome: Poisson closes it underneath, where no point is (down to its cube's floor)
    whole, _ = poisson_mesh(p[top], n[top], colour_of(p[top]), depth=6, trim=0)
    invented = np.mean(whole.vertices[:, 2] < -0.1)
    assert whole.vertices[:, 2].min() < -0.3 and invented > 0.1
    # A quantile above the share of the invented surface (12 % of the vertices here) removes it all.
    dome, trimmed = poisson_mesh(p[top], n[top], colour_of(p[top]), depth=6, trim=0.2)
    assert trimmed > 0 and not closed(dome).is_watertight
    assert dome.vertices[:, 2].min() > -0.05 and np.abs(np.linalg.norm(dome.vertices, axis=1) - 1).max() < 0.01


def test_the_orientation_comes_from_the_normals():
    p, n = sphere(4000)
    inside_out, _ = poisson_mesh(p, -n, colour_of(p), depth=6, trim=0)
    assert closed(inside_out).volume == pytest.approx(-4 / 3 * np.pi, rel=0.01)  # every face seen from inside
    signs = np.where(RNG.random(len(p)) < 0.5, -1.0, 1.0)[:, None]
    scrambled, _ = poisson_mesh(p, n * signs, colour_of(p), depth=6, trim=0)
    assert np.abs(np.linalg.norm(scrambled.vertices, axis=1) - 1).max() > 0.2  # no sphere without orientation


def test_voxel_average_keeps_the_budget_and_the_surface():
    p, n = sphere(40_000)
    c = colour_of(p)
    same = voxel_average(p, n, c, 40_000)
    assert same[3] == 0 and np.array_equal(same[0], p)
    q, qn, qc, voxel = voxel_average(p, n, c, 5000)
    assert 2500 <= len(q) <= 5000 and voxel > 0
    assert np.allclose(np.linalg.norm(qn, axis=1), 1) and np.abs(np.linalg.norm(q, axis=1) - 1).max() < voxel
    assert np.abs(qc.astype(int) - colour_of(q)).max() <= 0.5 * 255 * voxel * np.sqrt(3) + 1


def sphere_reconstruction(normal_sign=1.0, size=40):
    """A two-view Reconstruction of the unit sphere: view 0 at z = -30 sees the half facing it, view 1
    at z = +30 the other; normals outwards, colours from position, every pixel kept."""
    S, H, W = 2, size, size
    p, n = sphere(S * H * W, np.random.default_rng(1))
    p[: H * W, 2], n[: H * W, 2] = -np.abs(p[: H * W, 2]), -np.abs(n[: H * W, 2])
    p[H * W:, 2], n[H * W:, 2] = np.abs(p[H * W:, 2]), np.abs(n[H * W:, 2])
    c2w = np.stack([np.eye(4), np.diag([1.0, -1, -1, 1])])
    c2w[:, 2, 3] = [-30, 30]  # 97 % of each half faces its camera (the rim |z| < 1/30 does not)
    K = np.tile(np.array([[50.0, 0, W / 2], [0, 50, H / 2], [0, 0, 1]]), (S, 1, 1))
    dense = lambda x: x.reshape(S, H, W, *x.shape[1:]).astype(np.float32)  # noqa: E731
    ones = np.ones((S, H, W), np.float32)
    return Reconstruction(
        names=["a.png", "b.png"], original_sizes=np.array([[W, H]] * S), transforms=np.array([[1.0, 1, 0, 0]] * S),
        crop_boxes=np.array([[0, 0, W, H]] * S), c2w=c2w, K=K, K_processed=K, images=colour_of(p).reshape(S, H, W, 3),
        depth=3 * ones, depth_conf=ones, points=dense(p), points_conf=ones, normals_cam=dense(n),
        normals_world=dense(n * normal_sign), normals_conf=ones, mask=np.ones((S, H, W), bool),
        gaussian_means=np.zeros((0, 3)), gaussian_scales=np.zeros((0, 3)), gaussian_quats=np.zeros((0, 4)),
        gaussian_opacities=np.zeros(0), gaussian_sh_dc=np.zeros((0, 3)), info={"frame": "first_camera"})


def test_a_reconstruction_mesh_uses_its_kept_points_within_the_budget():
    recon = sphere_reconstruction()
    recon.mask[1, :, : recon.mask.shape[2] // 2] = False  # dropped pixels make no surface
    mesh, info = reconstruction_mesh(recon, MeshOptions(depth=6, trim=0, max_points=2000))
    assert info["points"] == recon.mask.sum() and 1000 <= info["points_used"] <= 2000 and info["voxel_size"] > 0
    assert info["options"]["views"] == [0, 1] and info["vertices"] == len(mesh.vertices) > 0
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 0.05 and closed(mesh).volume > 0


def test_estimated_normals_make_the_same_sphere_even_from_inverted_predictions():
    recon = sphere_reconstruction(normal_sign=-1.0)  # the predicted normals are not read
    mesh, info = reconstruction_mesh(recon, MeshOptions(depth=6, trim=0, normals="estimated"))
    assert info["options"]["normals"] == "estimated" and info["normals_facing_camera"] > 0.95
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1).max() < 0.05 and closed(mesh).volume > 0


def test_estimated_normals_fit_planes_and_face_the_camera():
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.zeros(500)])  # z = 0, seen from z = 5 and z = -5
    centres = np.where(np.arange(500)[:, None] < 250, [0, 0, 5.0], [0, 0, -5.0])
    normals = estimated_normals(plane, centres)
    np.testing.assert_allclose(normals[:250], [[0, 0, 1]] * 250, atol=1e-6)
    np.testing.assert_allclose(normals[250:], [[0, 0, -1]] * 250, atol=1e-6)


def test_depth_meshes_join_kept_pixels_within_the_edge_threshold_facing_the_camera():
    depth = np.full((4, 5), 2.0)
    depth[:, 3:] = 2.1  # a 5 % step between columns 2 and 3: no quad across it at 3 %
    mask = np.ones((4, 5), bool)
    mask[0, 0] = False
    quads = depth_grid_quads(mask, depth)
    assert quads.shape == (3, 4) and not quads[:, 2].any() and not quads[0, 0]
    assert quads.sum() == 3 * 4 - 3 - 1 and depth_grid_quads(mask, depth, edge_threshold=0.06).sum() == 3 * 4 - 1
    recon = sphere_reconstruction(size=8)
    recon.depth[:] = 3.0
    mesh = depth_meshes(recon, views=[0])
    assert len(mesh.faces) == 2 * 7 * 7 and len(mesh.vertices) == 64 and mesh.faces.max() < 64
    # pixels on a plane in front of the camera: every triangle's normal points back at it
    v, u = np.mgrid[0:8, 0:8] + 0.5
    recon.points[0] = np.stack([(u - 4) / 50 * 3, (v - 4) / 50 * 3, np.full((8, 8), 3.0)], -1) + [0, 0, -30]
    tri = depth_meshes(recon, views=[0])
    t = tri.vertices[tri.faces]
    assert (np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])[:, 2] < 0).all()  # towards the camera at z = -30


def test_normals_facing_away_from_their_cameras_are_refused():
    with pytest.raises(MeshError, match="face away from their cameras on 97 %"):
        reconstruction_mesh(sphere_reconstruction(normal_sign=-1.0), MeshOptions(depth=6))


@pytest.mark.parametrize("options, message", [
    (MeshOptions(depth=4), "depth must be a whole number from 5 to 12, got 4"),
    (MeshOptions(depth=9.5), "got 9.5"),
    (MeshOptions(trim=1.0), r"trim must be a quantile in \[0, 1\), got 1.0"),
    (MeshOptions(trim=float("nan")), "got nan"),
    (MeshOptions(triangles=-1), "triangles must be a whole number >= 0"),
    (MeshOptions(views=(0, 3)), r"views \[3\] are not view indices of this input \(0 to 1\)"),
    (MeshOptions(views=(1, 1)), "needs 2 or more views, got 1: the points of one view see one side"),
    (MeshOptions(normals="guessed"), "normals must be one of predicted, estimated, got 'guessed'"),
])
def test_bad_options_are_refused_naming_the_value(options, message):
    with pytest.raises(MeshError, match=message):
        options.check(2)


def test_one_view_is_refused():
    with pytest.raises(MeshError, match="needs 2 or more views, got 1"):
        MeshOptions().check(1)


@pytest.mark.parametrize("option, value", [("--mesh-depth", "nan"), ("--mesh-depth", "13"), ("--mesh-trim", "-0.1"),
                                           ("--mesh-trim", "inf"), ("--mesh-trim", "1"), ("--mesh-triangles", "-5"),
                                           ("--mesh-views", "-1"), ("--mesh-max-points", "10")])
def test_the_cli_refuses_bad_mesh_options_naming_them(option, value, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["in", "--out", "o", "--mesh", option, value])
    error = capsys.readouterr().err
    assert option in error and repr(value) in error, error


def test_the_mesh_round_trips_through_the_result_folder(tmp_path):
    recon = sphere_reconstruction()
    recon.mesh, recon.info["mesh"] = reconstruction_mesh(recon, MeshOptions(depth=6, trim=0))
    files = write_outputs(recon, tmp_path, formats=[])
    assert files == {"mesh": "mesh.ply", "mesh_glb": "mesh.glb"}
    back = Reconstruction.load(tmp_path)
    for name in ("vertices", "faces", "colors"):
        assert np.array_equal(getattr(back.mesh, name), getattr(recon.mesh, name)), name
    assert json.loads((tmp_path / "result.json").read_text())["mesh"]["faces"] == len(recon.mesh.faces)
    assert previous_result_problem(tmp_path) is None  # --overwrite may replace it
    glb = trimesh.load(tmp_path / "mesh.glb", force="mesh", process=False)
    assert np.allclose(glb.vertices, recon.mesh.vertices * [1, -1, -1], atol=1e-6)  # glTF: y up
    srgb = recon.mesh.colors / 255.0
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    assert np.abs(glb.visual.vertex_colors[:, :3] / 255.0 - linear).max() <= 0.5 / 255 + 1e-9

    (tmp_path / "mesh.ply").write_bytes((tmp_path / "mesh.ply").read_bytes()[:-7])
    with pytest.raises(ResultError, match="mesh.ply: truncated"):
        Reconstruction.load(tmp_path)
    for name in ("mesh.ply", "mesh.glb"):
        (tmp_path / name).unlink()
    meta = json.loads((tmp_path / "result.json").read_text())
    del meta["files"]["mesh"], meta["files"]["mesh_glb"], meta["mesh"]
    (tmp_path / "result.json").write_text(json.dumps(meta))  # a folder written before meshes existed
    assert Reconstruction.load(tmp_path).mesh is None


def test_a_request_with_a_mesh_is_the_cli_options():
    args = build_parser().parse_args(Request(["a", "b"], "o", mesh=True, mesh_depth=7, mesh_trim=0.2).arguments())
    assert args.mesh and args.mesh_depth == 7 and args.mesh_trim == 0.2
    plain = build_parser().parse_args(Request(["a", "b"], "o", mesh_depth=7).arguments())
    assert not plain.mesh and plain.mesh_depth == MeshOptions().depth  # the knobs go with --mesh only

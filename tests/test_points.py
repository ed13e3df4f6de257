"""Point clouds: the readers (PLY, text, LAS), depth back-projection against surfaces rendered
here, one leaf out of a plant, the PLY writer, the checks and the cloud-vs-mesh figure."""

import time

import numpy as np
import pytest

import wiltfit
from wiltfit import WiltfitError
from wiltfit.points import (
    MAX_EXTENT_CM,
    PointCloud,
    check_cloud,
    points_from_depth,
    read_points,
    select_leaf,
    write_points_ply,
)


def dyadic(rng, shape, lo=-8.0, hi=8.0, denom=64):
    """Random values that float32 and a short decimal both hold exactly."""
    return rng.integers(int(lo * denom), int(hi * denom), size=shape) / denom


# ----------------------------------------------------------------------------- PLY
@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_trimesh_mesh_ply_reads_back_every_column(tmp_path, rng, encoding):
    import trimesh
    from trimesh.exchange.ply import export_ply

    n = 40
    V = dyadic(rng, (n, 3))
    N = dyadic(rng, (n, 3), -1, 1, 16)
    C = rng.integers(0, 256, (n, 4), dtype=np.uint8)
    C[:, 3] = 200
    nir = dyadic(rng, n, 0, 1, 256).astype(np.float32)
    lab = rng.integers(0, 7, n).astype(np.int32)
    F = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])
    mesh = trimesh.Trimesh(V, F, vertex_normals=N, vertex_colors=C,
                           vertex_attributes={"nir": nir, "label": lab}, process=False)
    path = tmp_path / "leaf.ply"
    path.write_bytes(export_ply(mesh, encoding=encoding, vertex_normal=True))

    cloud = read_points(path)
    assert len(cloud) == n  # every vertex, the faces ignored, nothing merged
    np.testing.assert_array_equal(cloud.xyz, V)
    np.testing.assert_array_equal(cloud.normals, N)
    np.testing.assert_array_equal(cloud.colors, C[:, :3])
    np.testing.assert_array_equal(cloud.labels, lab)
    assert cloud.labels.dtype == np.int64
    assert sorted(cloud.extra) == ["alpha", "nir"]
    np.testing.assert_array_equal(cloud.extra["nir"], nir)
    np.testing.assert_array_equal(cloud.extra["alpha"], np.full(n, 200))


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_trimesh_point_cloud_ply_with_unit(tmp_path, rng, encoding):
    import trimesh

    V = dyadic(rng, (25, 3), -50, 50)  # mm
    C = rng.integers(0, 256, (25, 4), dtype=np.uint8)
    path = tmp_path / "pc.ply"
    path.write_bytes(trimesh.PointCloud(V, colors=C).export(file_type="ply", encoding=encoding))
    cloud = read_points(path, unit="mm")
    np.testing.assert_allclose(cloud.xyz, V / 10.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cloud.colors, C[:, :3])
    assert cloud.normals is None and cloud.labels is None


def _ply_bytes(fmt: str, props: list[tuple[str, str, np.ndarray]], faces=None) -> bytes:
    """A PLY file written field by field, without any PLY library: ``props`` are
    (PLY type, name, values); ``fmt`` ascii, binary_little_endian or binary_big_endian."""
    types = {"float": "f4", "double": "f8", "uchar": "u1", "int": "i4", "ushort": "u2"}
    n = len(props[0][2])
    head = ["ply", f"format {fmt} 1.0", "comment written by hand", f"element vertex {n}"]
    head += [f"property {t} {name}" for t, name, _ in props]
    if faces is not None:
        head += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode()
    if fmt == "ascii":
        rows = [" ".join(repr(v[i].item()) for _, _, v in props) for i in range(n)]
        if faces is not None:
            rows += [f"{len(f)} " + " ".join(map(str, f)) for f in faces]
        return out + ("\n".join(rows) + "\n").encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    rec = np.empty(n, dtype=[(name, e + types[t]) for t, name, _ in props])
    for _, name, v in props:
        rec[name] = v
    out += rec.tobytes()
    if faces is not None:
        for f in faces:
            out += np.array([len(f)], "u1").tobytes() + np.asarray(f, e + "i4").tobytes()
    return out


@pytest.mark.parametrize("fmt", ["binary_big_endian", "binary_little_endian", "ascii"])
def test_hand_written_ply_float_colours_and_named_label(tmp_path, rng, fmt):
    n = 30
    xyz = dyadic(rng, (n, 3))
    rgb = rng.integers(0, 256, (n, 3)) / 255.0  # float colours in [0, 1]
    cls = rng.integers(0, 4, n)
    nir = dyadic(rng, n, 0, 1, 1024)
    props = [("double", "x", xyz[:, 0]), ("double", "y", xyz[:, 1]), ("double", "z", xyz[:, 2]),
             ("float", "r", rgb[:, 0].astype(np.float32)), ("float", "g", rgb[:, 1].astype(np.float32)),
             ("float", "b", rgb[:, 2].astype(np.float32)),
             ("int", "class", cls), ("double", "nir", nir), ("ushort", "scan_id", np.arange(n))]
    path = tmp_path / "hand.ply"
    path.write_bytes(_ply_bytes(fmt, props, faces=[[0, 1, 2], [1, 2, 3]]))

    cloud = read_points(path, label_column="CLASS")
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.colors, np.round(rgb * 255))
    np.testing.assert_array_equal(cloud.labels, cls)
    np.testing.assert_array_equal(cloud.extra["nir"], nir)
    np.testing.assert_array_equal(cloud.extra["scan_id"], np.arange(n))
    assert "class" not in cloud.extra

    plain = read_points(path)  # no label_column: "class" is just another column
    assert plain.labels is None
    np.testing.assert_array_equal(plain.extra["class"], cls)
    with pytest.raises(WiltfitError, match="no column 'scalar_label'"):
        read_points(path, label_column="scalar_label")


def test_ply_writer_round_trip_exact_and_readable_by_trimesh(tmp_path, rng):
    from trimesh.exchange.ply import load_ply

    n = 500
    cloud = PointCloud(
        rng.normal(size=(n, 3)) * 7.3,
        normals=rng.normal(size=(n, 3)),
        colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        weights=rng.random(n),
        labels=rng.integers(-3, 10, n),
        extra={"nir": rng.random(n).astype(np.float32), "hits": rng.integers(0, 2**40, n),
               "ok": rng.random(n) > 0.5},
    )
    path = tmp_path / "out.ply"
    write_points_ply(path, cloud)
    back = read_points(path)
    for col in ("xyz", "normals", "colors", "weights", "labels"):
        np.testing.assert_array_equal(getattr(back, col), getattr(cloud, col), err_msg=col)
    assert sorted(back.extra) == ["hits", "nir", "ok"]
    np.testing.assert_array_equal(back.extra["nir"], cloud.extra["nir"])
    np.testing.assert_array_equal(back.extra["hits"], cloud.extra["hits"])  # beyond int32: double
    np.testing.assert_array_equal(back.extra["ok"], cloud.extra["ok"].astype(np.uint8))
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    # another parser reads the same coordinates
    with open(path, "rb") as fh:
        raw = load_ply(fh)["metadata"]["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(np.column_stack([raw["x"], raw["y"], raw["z"]]), cloud.xyz)

    with pytest.raises(WiltfitError, match="folder does not exist"):
        write_points_ply(tmp_path / "nope" / "x.ply", cloud)
    with pytest.raises(WiltfitError, match="must be a PointCloud"):
        write_points_ply(path, cloud.xyz)


# ----------------------------------------------------------------------------- text
def test_csv_with_header_and_units(tmp_path, rng):
    xyz = dyadic(rng, (12, 3), -0.5, 0.5)
    rgb = rng.integers(0, 256, (12, 3))
    lab = rng.integers(0, 3, 12)
    lines = ["X, Y, Z, Red, Green, Blue, label, NIR"]
    lines += [", ".join(map(str, [*p, *c, int(l), 0.5])) for p, c, l in zip(xyz, rgb, lab)]
    path = tmp_path / "leaf.csv"
    path.write_text("\n".join(lines) + "\n")
    for unit, scale in (("mm", 0.1), ("cm", 1.0), ("m", 100.0)):
        cloud = read_points(path, unit=unit)
        np.testing.assert_allclose(cloud.xyz, xyz * scale, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(cloud.colors, rgb)
    np.testing.assert_array_equal(cloud.labels, lab)
    np.testing.assert_array_equal(cloud.extra["NIR"], np.full(12, 0.5))


def test_cloudcompare_header_comments_and_normals(tmp_path, rng):
    xyz = dyadic(rng, (8, 3))
    nrm = dyadic(rng, (8, 3), -1, 1, 8)
    body = "\n".join(" ".join(map(str, [*p, *q])) for p, q in zip(xyz, nrm))
    path = tmp_path / "cc.txt"
    path.write_text(f"//X Y Z Nx Ny Nz\n# exported\n\n{body}\n")
    cloud = read_points(path)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.normals, nrm)


def test_headerless_columns(tmp_path, rng):
    xyz = dyadic(rng, (20, 3))
    save = lambda name, a, fmt="%.10g": (np.savetxt(tmp_path / name, a, fmt=fmt), tmp_path / name)[1]  # noqa: E731

    c3 = read_points(save("a.xyz", xyz))
    np.testing.assert_array_equal(c3.xyz, xyz)
    assert c3.colors is None and c3.normals is None and not c3.extra

    rgb = rng.integers(0, 256, (20, 3))
    c6 = read_points(save("b.xyz", np.column_stack([xyz, rgb])))
    np.testing.assert_array_equal(c6.colors, rgb)
    assert c6.normals is None

    nrm = rng.normal(size=(20, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm[0] = (0, 0, 1)  # integral and unit: still a normal
    c6n = read_points(save("c.xyz", np.column_stack([xyz, nrm]), "%.17g"))
    np.testing.assert_array_equal(c6n.normals, nrm)
    assert c6n.colors is None

    lab = rng.integers(0, 5, (20, 1))
    c7 = read_points(save("d.txt", np.column_stack([xyz, rgb, lab])))
    np.testing.assert_array_equal(c7.colors, rgb)
    np.testing.assert_array_equal(c7.labels, lab[:, 0])

    c5 = read_points(save("e.txt", np.column_stack([xyz, rgb[:, :2] + 0.5])))  # nothing to name
    assert sorted(c5.extra) == ["column4", "column5"]
    np.testing.assert_array_equal(c5.extra["column5"], rgb[:, 1] + 0.5)


def test_pts_with_count_line_and_intensity(tmp_path, rng):
    xyz = dyadic(rng, (6, 3))
    inten = rng.integers(-2048, 2047, 6)
    rgb = rng.integers(0, 256, (6, 3))
    rows = "\n".join(" ".join(map(str, [*p, i, *c])) for p, i, c in zip(xyz, inten, rgb))
    path = tmp_path / "scan.pts"
    path.write_text(f"6\n{rows}\n")
    cloud = read_points(path, unit="mm")
    np.testing.assert_allclose(cloud.xyz, xyz / 10, rtol=1e-15)
    np.testing.assert_array_equal(cloud.extra["intensity"], inten)
    np.testing.assert_array_equal(cloud.colors, rgb)


# ----------------------------------------------------------------------------- LAS
def test_las_round_trip(tmp_path, rng):
    laspy = pytest.importorskip("laspy")

    n = 300
    xyz_m = rng.uniform(-0.2, 0.2, (n, 3)) + (10.0, 20.0, 0.5)  # metres, georeferenced-ish
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([1e-5, 1e-5, 1e-5])
    header.offsets = np.array([10.0, 20.0, 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz_m.T
    rgb8 = rng.integers(0, 256, (n, 3))
    las.red, las.green, las.blue = (rgb8 * 257).astype(np.uint16).T  # 16-bit as LAS stores it
    cls = rng.integers(0, 20, n).astype(np.uint8)
    las.classification = cls
    las.intensity = rng.integers(0, 65535, n).astype(np.uint16)
    las.user_data = rng.integers(0, 9, n).astype(np.uint8)
    path = tmp_path / "plant.las"
    las.write(path)

    cloud = read_points(path, unit="m")
    np.testing.assert_allclose(cloud.xyz, xyz_m * 100, atol=1e-3 + 1e-9)  # 1e-5 m steps
    np.testing.assert_array_equal(cloud.colors, rgb8)
    np.testing.assert_array_equal(cloud.labels, cls)
    np.testing.assert_array_equal(cloud.extra["intensity"], np.asarray(las.intensity))
    other = read_points(path, unit="m", label_column="user_data")
    np.testing.assert_array_equal(other.labels, np.asarray(las.user_data))
    assert np.ptp(read_points(path, unit="mm").xyz, axis=0).max() < 0.04  # just scaled
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"LASF" + bytes(60))
    with pytest.raises(WiltfitError, match="bad.las' is not a readable LAS file"):
        read_points(bad)
    with pytest.raises(WiltfitError, match="no dimension 'leaf_id'"):
        read_points(path, unit="m", label_column="leaf_id")


def test_las_without_laspy_says_how_to_install(tmp_path, monkeypatch):
    import sys

    path = tmp_path / "x.las"
    path.write_bytes(b"LASF" + bytes(300))
    monkeypatch.setitem(sys.modules, "laspy", None)
    with pytest.raises(WiltfitError, match=r"pip install 'wiltfit\[las\]'"):
        read_points(path)


# ----------------------------------------------------------------------------- depth images
K = np.array([[420.0, 0.0, 79.5], [0.0, 410.0, 61.0], [0.0, 0.0, 1.0]])
H, W = 120, 160


def _rays(K=K):
    """The ray ``K^-1 (u, v, 1)`` of every pixel, (H, W, 3)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)
    return pix @ np.linalg.inv(K).T


PLANE_N = np.array([0.3, -0.5, -1.0]) / np.linalg.norm([0.3, -0.5, -1.0])
PLANE_P = np.array([1.0, -2.0, 45.0])  # cm, camera frame
SPHERE_C, SPHERE_R = np.array([-1.5, 1.0, 30.0]), 4.0


def _render_plane_mm():
    """Depth (z, mm, rounded to uint16 like a sensor) of a tilted plane, by ray intersection."""
    r = _rays()
    t = (PLANE_N @ PLANE_P) / (r @ PLANE_N)  # z of the hit, since r_z = 1
    return np.round(t * 10.0).astype(np.uint16)


def _render_sphere_m(K=K):
    """Depth (z, m, float) of the near cap of a sphere; NaN where the ray misses it."""
    r = _rays(K)
    rc = r @ SPHERE_C
    rr = np.sum(r * r, axis=-1)
    disc = rc**2 - rr * (SPHERE_C @ SPHERE_C - SPHERE_R**2)
    t = np.where(disc >= 0, (rc - np.sqrt(np.maximum(disc, 0))) / rr, np.nan)
    return t / 100.0


def _world_to_cv(X):
    return np.column_stack([X[:, 0], -X[:, 2], X[:, 1]])


def test_depth_plane_and_sphere_lie_on_their_surfaces():
    depth = _render_plane_mm()
    cloud = points_from_depth(depth, K)
    assert len(cloud) == H * W
    cam = _world_to_cv(cloud.xyz)
    assert np.abs((cam - PLANE_P) @ PLANE_N).max() < 0.1  # mm rounding stays well inside 1 mm
    # +Z is up: the top image row is higher than the bottom one; +Y is forward
    top, bottom = cloud.xyz[cloud.extra["v"] == 0], cloud.xyz[cloud.extra["v"] == H - 1]
    assert top[:, 2].min() > bottom[:, 2].max()
    assert np.all(cloud.xyz[:, 1] > 0)
    np.testing.assert_array_equal(cloud.extra["u"][:W], np.arange(W))

    sphere = _render_sphere_m()
    hit = np.isfinite(sphere)
    cs = points_from_depth(sphere, K, depth_unit="m")
    assert len(cs) == hit.sum() > 500
    cam = _world_to_cv(cs.xyz)
    assert np.abs(np.linalg.norm(cam - SPHERE_C, axis=1) - SPHERE_R).max() < 1e-6  # float depth: exact
    assert np.all(cam[:, 2] <= SPHERE_C[2] + 1e-9)  # the near cap only

    skewed = K.copy()
    skewed[0, 1] = 40.0  # a skewed pixel grid
    cs = points_from_depth(_render_sphere_m(skewed), skewed, depth_unit="m")
    cam = _world_to_cv(cs.xyz)
    assert np.abs(np.linalg.norm(cam - SPHERE_C, axis=1) - SPHERE_R).max() < 1e-6  # float depth: exact


def test_depth_with_camera_to_world_mask_and_colour(rng):
    depth = _render_plane_mm()
    a = np.deg2rad(35.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]) @ np.array(
        [[1, 0, 0], [0, 0, 1], [0, -1, 0.0]]
    ).T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (5.0, -3.0, 20.0)
    mask = np.zeros((H, W), bool)
    mask[20:90, 30:140] = True
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    cloud = points_from_depth(depth, K, mask=mask, rgb=rgb, camera_to_world=T)
    assert len(cloud) == mask.sum()
    cam = (cloud.xyz - T[:3, 3]) @ R  # world -> camera
    assert np.abs((cam - PLANE_P) @ PLANE_N).max() < 0.1
    np.testing.assert_array_equal(cloud.colors, rgb[cloud.extra["v"], cloud.extra["u"]])
    assert mask[cloud.extra["v"], cloud.extra["u"]].all()
    # the default frame is camera_to_world = [X = x, Y = z, Z = -y]
    D = np.eye(4)
    D[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    np.testing.assert_allclose(points_from_depth(depth, K, camera_to_world=D).xyz,
                               points_from_depth(depth, K).xyz, atol=1e-12)


def test_depth_skips_zero_nan_and_checks_its_input():
    d = np.full((4, 5), 300.0)
    d[0, 0], d[1, 1], d[2, 2] = 0.0, np.nan, np.inf
    assert len(points_from_depth(d, K)) == 17
    with pytest.raises(WiltfitError, match="negative"):
        points_from_depth(-d, K)
    with pytest.raises(WiltfitError, match="no valid pixel"):
        points_from_depth(np.zeros((4, 5)), K)
    with pytest.raises(WiltfitError, match=r"depth must be an \(H, W\) image"):
        points_from_depth(np.ones((4, 5, 3)), K)
    with pytest.raises(WiltfitError, match="K must be a 3x3 pinhole"):
        points_from_depth(d, K[:2])
    bad = K.copy()
    bad[0, 0] = -1
    with pytest.raises(WiltfitError, match="focal lengths"):
        points_from_depth(d, bad)
    with pytest.raises(WiltfitError, match="depth_unit must be one of"):
        points_from_depth(d, K, depth_unit="inch")
    with pytest.raises(WiltfitError, match="mask must have the depth image's shape"):
        points_from_depth(d, K, mask=np.ones((5, 4), bool))
    with pytest.raises(WiltfitError, match="rgb must have the depth image's size"):
        points_from_depth(d, K, rgb=np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(WiltfitError, match="rotation"):
        points_from_depth(d, K, camera_to_world=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(WiltfitError, match=r"across read with unit 'm'.*pass mask="):
        points_from_depth(d, K, depth_unit="m")  # 300 m away: the unit is wrong


# ----------------------------------------------------------------------------- one leaf
def _blob(rng, n, half_axes):
    """``n`` points spread at random over a curved ellipse of the given half axes, cm."""
    r, a = np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    x, y = r * np.cos(a) * half_axes[0], r * np.sin(a) * half_axes[1]
    return np.column_stack([x, y, 0.05 * x**2 + rng.normal(0, 0.02, n)])


def _two_blobs(rng, n=(1500, 600)):
    a = _blob(rng, n[0], (8.0, 4.0))
    b = _blob(rng, n[1], (4.0, 2.0)) + (20.0, 0.0, 5.0)
    labels = np.r_[np.full(n[0], 3), np.full(n[1], 8)]
    return PointCloud(np.concatenate([a, b]), labels=labels, extra={"i": np.arange(sum(n))})


def test_select_leaf_by_seed_label_and_largest(rng):
    cloud = _two_blobs(rng)
    small = select_leaf(cloud, seed_xyz=(20.0, 0.5, 5.3))
    assert sorted(small.extra["i"]) == list(range(1500, 2100))
    big = select_leaf(cloud)
    np.testing.assert_array_equal(np.sort(big.extra["i"]), np.arange(1500))
    lab = select_leaf(cloud, label=8)
    assert len(lab) == 600 and set(lab.labels) == {8}
    both = select_leaf(cloud, label=3, seed_xyz=(0, 0, 0))
    assert len(both) == 1500
    # an explicit radius large enough merges them
    assert len(select_leaf(cloud.subset(np.arange(0, 2100, 3)), radius_cm=15.0)) == 700
    # also an (N, 3) array
    assert len(select_leaf(cloud.xyz, seed_xyz=(20, 0, 5))) == 600


def test_select_leaf_errors(rng):
    cloud = _two_blobs(rng)
    with pytest.raises(WiltfitError, match=r"label 5 is not in the cloud \(its labels: 3, 8\)"):
        select_leaf(cloud, label=5)
    with pytest.raises(WiltfitError, match="has no labels"):
        select_leaf(PointCloud(cloud.xyz), label=3)
    with pytest.raises(WiltfitError, match=r"seed_xyz .* cm from the nearest point"):
        select_leaf(cloud, seed_xyz=(0.0, 0.0, 80.0))
    with pytest.raises(WiltfitError, match="seed_xyz must be a point"):
        select_leaf(cloud, seed_xyz=(0.0, 0.0))
    with pytest.raises(WiltfitError, match="radius_cm must be a positive number"):
        select_leaf(cloud, radius_cm=-1)
    with pytest.raises(WiltfitError, match="use a smaller radius"):
        select_leaf(PointCloud(rng.normal(size=(40000, 3))), radius_cm=50.0)


def test_select_leaf_200k_points_is_quick(rng):
    n = 200_000
    u = rng.uniform(0, 1, (n, 2))
    leaf = np.column_stack([u[:, 0] * 30, u[:, 1] * 12, np.sin(u[:, 0] * 3) * 2])
    leaf[n // 2:] += (0.0, 20.0, 0.0)  # two leaves
    cloud = PointCloud(leaf)
    t = time.perf_counter()
    one = select_leaf(cloud, seed_xyz=leaf[0])
    took = time.perf_counter() - t
    assert len(one) == n // 2
    assert took < 5.0, f"select_leaf took {took:.2f} s for 200k points"  # about 0.5 s alone


# ----------------------------------------------------------------------------- errors
def test_no_points_is_an_error(tmp_path):
    empty_ply = tmp_path / "empty.ply"
    empty_ply.write_bytes(_ply_bytes("binary_little_endian", [("float", c, np.zeros(0)) for c in "xyz"]))
    header_only = tmp_path / "empty.csv"
    header_only.write_text("x,y,z\n")
    blank = tmp_path / "blank.xyz"
    blank.write_text("\n\n")
    for p in (empty_ply, header_only, blank):
        with pytest.raises(WiltfitError, match=rf"point file '.*{p.name}' has no points"):
            read_points(p)


def test_nan_coordinates_are_an_error(tmp_path):
    p = tmp_path / "nan.csv"
    p.write_text("x,y,z\n1,2,3\n4,nan,6\n")
    with pytest.raises(WiltfitError, match=r"nan.csv' has 1 of 2 points with NaN or infinite coordinates \(the first is point 1"):
        read_points(p)
    q = tmp_path / "nan.ply"
    q.write_bytes(_ply_bytes("ascii", [("float", "x", np.array([0.0, np.inf])),
                                       ("float", "y", np.zeros(2)), ("float", "z", np.zeros(2))]))
    with pytest.raises(WiltfitError, match="nan.ply' has 1 of 2 points with NaN or infinite"):
        read_points(q)


def test_a_unit_that_makes_the_leaf_too_long(tmp_path):
    p = tmp_path / "leaf_mm.xyz"
    p.write_text("0 0 0\n345 0 0\n")  # a 34.5 cm leaf in mm
    assert read_points(p, unit="mm").xyz[1, 0] == pytest.approx(34.5)
    with pytest.raises(WiltfitError, match=r"leaf_mm.xyz' is 345 cm across read with unit 'cm'.*is the unit right\? \(with 'mm' it would be 34.5 cm\)"):
        read_points(p)
    with pytest.raises(WiltfitError, match=r"34500 cm across read with unit 'm'"):
        read_points(p, unit="m")
    with pytest.raises(WiltfitError, match="unit must be one of 'mm', 'cm', 'm'; got 'in'"):
        read_points(p, unit="in")


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(WiltfitError, match=r"'.*missing.ply' does not exist"):
        read_points(tmp_path / "missing.ply")
    odd = tmp_path / "leaf.obj"
    odd.write_text("v 0 0 0\n")
    with pytest.raises(WiltfitError, match=r"leaf.obj' has an unknown extension '.obj'; .*\.ply"):
        read_points(odd)
    trunc = tmp_path / "trunc.ply"
    good = _ply_bytes("binary_little_endian", [("float", c, np.arange(10.0)) for c in "xyz"])
    trunc.write_bytes(good[:-7])
    with pytest.raises(WiltfitError, match="trunc.ply' is not a readable PLY file"):
        read_points(trunc)
    notply = tmp_path / "fake.ply"
    notply.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    with pytest.raises(WiltfitError, match="fake.ply' is not a PLY file"):
        read_points(notply)
    short = tmp_path / "short.ply"
    short.write_bytes(_ply_bytes("ascii", [("float", c, np.arange(10.0)) for c in "xyz"]).rsplit(b"\n", 4)[0])
    with pytest.raises(WiltfitError, match="short.ply' is (truncated or corrupt|not a readable PLY)"):
        read_points(short)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("1,2,3\n4,5\n")
    with pytest.raises(WiltfitError, match="ragged.csv' is not a table of numbers"):
        read_points(ragged)
    words = tmp_path / "words.txt"
    words.write_text("hello world\n1 2 3\n")
    with pytest.raises(WiltfitError, match="neither numbers nor a header naming x, y and z"):
        read_points(words)
    noz = tmp_path / "noz.csv"
    noz.write_text("x,y,h\n1,2,3\n")
    with pytest.raises(WiltfitError, match="neither numbers nor a header"):
        read_points(noz)
    binary = tmp_path / "bin.xyz"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(WiltfitError, match="bin.xyz' is not a text file"):
        read_points(binary)


def test_check_cloud_and_point_cloud_validation():
    a = check_cloud([[0, 0, 0], [1, 2, 3]])
    assert a.dtype == np.float64 and a.shape == (2, 3)
    for bad, msg in (([1, 2, 3], "ndim 1"), (np.zeros((4, 2)), r"shape \(4, 2\)"),
                     (np.zeros((0, 3)), "has no points"), (np.array([["a", "b", "c"]]), "real numbers"),
                     ([[0, 0, np.nan]], "NaN or infinite"), ([[0, 0, 0], [MAX_EXTENT_CM + 1, 0, 0]], "cm across")):
        with pytest.raises(WiltfitError, match=msg):
            check_cloud(bad, "leaf")
    assert check_cloud([[0, 0, 0], [500, 0, 0]], max_extent_cm=None).shape == (2, 3)

    c = PointCloud(np.zeros((3, 3)), weights=[1.0, 0.0, 2.0])
    assert len(c) == 3 and "3 points" in repr(c)
    with pytest.raises(ValueError):  # read-only arrays: the cloud is frozen
        c.xyz[0, 0] = 1.0
    with pytest.raises(Exception):
        c.xyz = np.ones((3, 3))
    with pytest.raises(WiltfitError, match="colors must be uint8"):
        PointCloud(np.zeros((3, 3)), colors=np.zeros((3, 3)))
    with pytest.raises(WiltfitError, match=r"normals must have shape \(3, 3\)"):
        PointCloud(np.zeros((3, 3)), normals=np.zeros((2, 3)))
    with pytest.raises(WiltfitError, match="weights must be >= 0"):
        PointCloud(np.zeros((3, 3)), weights=[1.0, -1.0, 0.0])
    with pytest.raises(WiltfitError, match="labels must hold integers"):
        PointCloud(np.zeros((3, 3)), labels=[0.5, 1, 2])
    with pytest.raises(WiltfitError, match="clashes"):
        PointCloud(np.zeros((3, 3)), extra={"Red": np.zeros(3)})
    with pytest.raises(WiltfitError, match="identifier"):
        PointCloud(np.zeros((3, 3)), extra={"two words": np.zeros(3)})
    with pytest.raises(WiltfitError, match="selection holds no points"):
        c.subset(np.zeros(3, bool))
    with pytest.raises(WiltfitError, match="must lie in"):
        c.subset([5])
    np.testing.assert_array_equal(c.subset([2, 0]).weights, [2.0, 1.0])


def test_public_names():
    for name in ("PointCloud", "read_points", "check_cloud", "points_from_depth", "select_leaf", "write_points_ply"):
        assert name in wiltfit.__all__
        assert getattr(wiltfit, name) is getattr(wiltfit.points, name)


# ----------------------------------------------------------------------------- the figure
def test_plot_points_fit_writes_a_png(tmp_path, rng):
    import matplotlib.pyplot as plt
    from PIL import Image

    from wiltfit.plotting import plot_points_fit

    # a curved strip mesh and points scattered 1 mm off it
    xs, ys = np.meshgrid(np.linspace(0, 12, 25), np.linspace(-3, 3, 9), indexing="ij")
    V = np.column_stack([xs.ravel(), ys.ravel(), -0.03 * xs.ravel() ** 2])
    idx = np.arange(V.shape[0]).reshape(xs.shape)
    F = np.concatenate([np.column_stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()]),
                        np.column_stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()])])
    P = V[rng.integers(0, len(V), 30000)] + (0, 0, 0.1)
    before = plt.get_fignums()
    t = time.perf_counter()
    fig = plot_points_fit(P, V, F, tmp_path / "fit.png", title="leaf 1")
    took = time.perf_counter() - t
    assert plt.get_fignums() == before  # no pyplot figure left open
    with Image.open(tmp_path / "fit.png") as im:
        assert im.format == "PNG" and im.size == (1300, 560)
        px = np.asarray(im.convert("RGB"))
    assert px.std() > 10  # something was drawn
    assert len(fig.axes) == 4  # 3D, side, top, colour bar
    cbar = fig.axes[-1]
    assert "mm" in cbar.get_ylabel()
    lo, hi = cbar.get_ylim()
    assert lo == 0.0 and 0.9 < hi < 1.3  # the points are 1 mm off the mesh
    assert took < 6.0
    with pytest.raises(WiltfitError, match="mesh_faces index vertices"):
        plot_points_fit(P, V, F + len(V))

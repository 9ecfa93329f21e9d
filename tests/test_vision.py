"""Vision: rendering, detection against known projections, tracking, video, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import run_cli
from tests._references import _blob_features_ref
from viscut.camera import Camera, intrinsic_matrix
from viscut.geometry import look_at
from viscut.mesh import box_mesh, embed_top
from viscut.controller.vision.markers import Tracker, detect
from viscut.plant.render import SceneView, render

K = intrinsic_matrix(600.0, 600.0, 319.5, 239.5)


def scene(cam_pos, n=7, radius=0.003, knife=True):
    """A box with red discs on its top and three green spheres above it (world = object)."""
    mesh = box_mesh((0.16, 0.08, 0.04), 0.01)
    xs = np.linspace(-0.05, 0.05, n)
    ys = np.where(np.arange(n) % 2 == 0, 0.012, -0.012)
    emb = embed_top(mesh, np.column_stack([xs, ys]))
    pos = mesh.node_rest.copy()
    c = emb.positions(mesh, pos)
    nrm = emb.normals(mesh, pos)
    km = np.array([[0.0, 0.0, 0.10], [-0.05, 0.0, 0.10], [-0.02, -0.03, 0.13]]) if knife else None
    blade = np.array([[0.0, 0.0, 0.06], [-0.02, 0.0, 0.06], [-0.02, 0.0, 0.09], [0.0, 0.0, 0.09]]) if knife else None
    cam = Camera(K, look_at(cam_pos, (0.0, 0.0, 0.03), (0, 0, 1)), 640, 480)
    view = SceneView(pos, mesh.surf_tris, c, nrm, radius, blade, km, 0.006)
    return cam, view


def errors(cam, view, img):
    d = detect(img)
    out = {}
    for col, X in (("red", view.feature_centres), ("green", view.knife_markers)):
        truth = cam.project(X)[0]
        found = d.points(col)
        if len(found) == 0:
            out[col] = (np.inf, 0)
            continue
        dist = np.linalg.norm(truth[:, None] - found[None], axis=2)
        nearest = dist.min(axis=1)
        out[col] = (float(np.sqrt(np.mean(nearest**2))), len(found))
    return out


@pytest.mark.parametrize("cam_pos,label", [((0.0, -0.42, 0.36), "default"), ((0.0, -0.45, 0.24), "steep")])
def test_detection_error_under_noise(cam_pos, label):
    cam, view = scene(cam_pos)
    rng = np.random.default_rng(3)
    errs = {"red": [], "green": []}
    for _ in range(5):
        img = render(cam, view, noise_sigma=5.0, rng=rng)
        e = errors(cam, view, img)
        for col in errs:
            rms, n = e[col]
            assert n == (7 if col == "red" else 3), f"{label}: {col} found {n}"
            errs[col].append(rms)
    for col, v in errs.items():
        rms = float(np.sqrt(np.mean(np.square(v))))
        print(f"{label}: {col} centroid rms {rms:.3f} px")
        assert rms <= 0.3, f"{label}: {col} centroid rms {rms:.3f} px > 0.3"


def test_noise_free_centroid_bias_is_small():
    """The projected disc/sphere centroid differs from the projected centre by < 0.15 px."""
    cam, view = scene((0.0, -0.42, 0.36))
    e = errors(cam, view, render(cam, view))
    assert e["red"][0] < 0.15 and e["green"][0] < 0.15, e


def test_rendering_occludes_and_is_seeded():
    cam, view = scene((0.0, -0.42, 0.36))
    a = render(cam, view, noise_sigma=2.0, rng=np.random.default_rng(1))
    b = render(cam, view, noise_sigma=2.0, rng=np.random.default_rng(1))
    c = render(cam, view, noise_sigma=2.0, rng=np.random.default_rng(2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # a marker on the far (bottom) face is hidden by the box
    v2 = SceneView(
        view.surface_pts, view.surface_tris, np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, -1.0]]), 0.005
    )
    assert len(detect(render(cam, v2)).points("red")) == 0


def test_surface_pass_and_sphere_silhouettes_equal_their_numpy_forms():
    """The renderer's object-surface pass (numba, ``_raster.surface_triangles``) gives the
    numpy reference's front triangles, pixel vertices, shades, depths and disc lift to the
    bit, on a deformed box seen from many camera poses, some with parts of the box behind the
    camera; the knife markers' silhouettes lie on their spheres, tangent to the view rays."""
    from viscut.plant._raster import surface_triangles
    from viscut.plant.render import Style, _surface_ref, sphere_outline, sphere_outlines

    rng = np.random.default_rng(5)
    mesh = box_mesh((0.16, 0.08, 0.04), 0.01)
    st = Style()
    fronts = []
    for k in range(40):
        pos = mesh.node_rest + rng.normal(0.0, 0.002, mesh.node_rest.shape)
        # every 4th camera sits inside the box's span, so some vertices are behind it
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        cam_pos = d * (0.05 if k % 4 == 0 else rng.uniform(0.2, 0.6))
        cam = Camera(
            K, look_at(cam_pos, rng.normal(0.0, 0.02, 3), (0, 0, 1) if abs(d[2]) < 0.9 else (0, 1, 0)), 640, 480
        )
        T = cam.T_cam_world
        P = np.ascontiguousarray(pos @ T[:3, :3].T + T[:3, 3])
        tri = mesh.surf_tris
        ref_px, ref_col, ref_depth, ref_lift = _surface_ref(cam, P, tri, st)
        nt = len(tri)
        px, col, depth, edge = (np.empty((nt, 3, 2), np.int32), np.empty((nt, 3), np.uint8), np.empty(nt), np.empty(nt))
        n = surface_triangles(
            P,
            tri.astype(np.int64),
            K[0, 0],
            K[1, 1],
            K[0, 2],
            K[1, 2],
            1e-3,
            16.0,
            np.asarray(st.sponge, float),
            st.ambient,
            px,
            col,
            depth,
            edge,
        )
        assert n == len(ref_px)
        assert np.array_equal(px[:n], ref_px) and np.array_equal(col[:n], ref_col)
        assert np.array_equal(depth[:n], ref_depth) and float(np.median(edge)) == ref_lift
        fronts.append(n / nt)
    assert min(fronts) < 0.45 < max(fronts)  # some poses cull more than the back half
    # the silhouettes: every rim point lies on its sphere, and the ray to it from the camera
    # is tangent there ((P - C) . P = 0); one sphere alone gives the same points
    C = rng.normal(0.0, 0.1, (5, 3)) + [0.0, 0.0, 0.5]
    batch = sphere_outlines(C, 0.006, 32)
    d = batch - C[:, None]
    assert np.allclose(np.linalg.norm(d, axis=2), 0.006, rtol=1e-12, atol=0)
    assert np.abs(np.einsum("msk,msk->ms", d, batch)).max() < 1e-15
    assert all(np.array_equal(batch[i], sphere_outline(C[i], 0.006, 32)) for i in range(len(C)))
    with pytest.raises(ValueError, match="inside a marker sphere"):
        sphere_outlines([[0.0, 0.0, 0.001]], 0.006)


def test_tracker_distractor_and_occlusion():
    """A right-coloured blob of the wrong size is rejected, a nearby one is not assigned, a
    hidden marker is reported missing and found again; identities never swap."""
    cam, view = scene((0.0, -0.42, 0.36), knife=False)
    truth = cam.project(view.feature_centres)[0]
    tr = Tracker(7)
    tr.init(truth)
    for k in range(12):
        img = render(cam, view, noise_sigma=2.0, rng=np.random.default_rng(k))
        # a large red distractor far from the markers, a tiny one 3 px from marker 2
        cv2.circle(img, (60, 60), 25, (30, 20, 210), -1)
        u, v = truth[2]
        cv2.circle(img, (int(u + 12), int(v + 3)), 1, (30, 20, 210), -1)
        hidden = 4 if 3 <= k < 7 else None
        if hidden is not None:  # cover marker 4 with a grey patch (the knife)
            u4, v4 = truth[4]
            cv2.rectangle(img, (int(u4 - 10), int(v4 - 10)), (int(u4 + 10), int(v4 + 10)), (180, 180, 185), -1)
        uv, vis = tr.update(k / 30.0, detect(img).points("red"))
        for i in range(7):
            if i == hidden:
                assert not vis[i] and np.all(np.isnan(uv[i]))
            else:
                assert vis[i], f"frame {k}: marker {i} lost"
                assert np.linalg.norm(uv[i] - truth[i]) < 0.5, f"frame {k}: marker {i} swapped or wrong"


def test_video_round_trip(tmp_path):
    """A video written with OpenCV and read back by `viscut track` gives the same tracks as
    detection on each frame."""
    cam, view = scene((0.0, -0.42, 0.36))
    path = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (640, 480))
    assert wr.isOpened()
    rng = np.random.default_rng(0)
    base_pts = view.feature_centres.copy()
    for k in range(8):
        view.feature_centres = base_pts + np.array([0.0005 * k, 0.0, 0.0])
        wr.write(render(cam, view, noise_sigma=2.0, rng=rng))
    wr.release()
    out = tmp_path / "tracks.csv"
    r = subprocess.run(
        [sys.executable, "-m", "viscut.cli", "track", str(path), "--out", str(out)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    rows = np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding="utf-8")
    cap = cv2.VideoCapture(str(path))
    k = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        d = detect(img)
        for col in ("red", "green"):
            mine = rows[(rows["frame"] == k) & (rows["colour"] == col)]
            assert mine["visible"].all()
            got = np.column_stack([mine["u"], mine["v"]])
            det = d.points(col)
            dist = np.linalg.norm(got[:, None] - det[None], axis=2).min(axis=1)
            assert dist.max() < 1e-3
        k += 1
    assert k == 8


def test_detect_json_and_bad_input(tmp_path):
    cam, view = scene((0.0, -0.42, 0.36))
    p = tmp_path / "f.png"
    cv2.imwrite(str(p), render(cam, view))
    r = run_cli("detect", str(p), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d) == {"red", "green"} and len(d["red"]) == 7 and len(d["green"]) == 3
    truth = cam.project(view.knife_markers)[0]
    got = np.array(d["green"])
    assert np.linalg.norm(truth[:, None] - got[None], axis=2).min(axis=1).max() < 0.3
    for args, word in (
        ((str(tmp_path / "missing.png"),), "no such file"),
        ((str(tmp_path / "bad.png"),), "not a readable image"),
    ):
        (tmp_path / "bad.png").write_text("not an image")
        r = run_cli("detect", *args)
        assert r.returncode == 2 and word in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "empty.avi").write_bytes(b"")
    r = run_cli("track", str(tmp_path / "empty.avi"), "--out", str(tmp_path / "t.csv"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # OpenCV's own warnings are silenced
    assert not (tmp_path / "t.csv").exists()


@pytest.mark.parametrize("gain", [0.35, 1.5])
def test_detection_under_dim_and_bright_light(gain):
    """A scene three times darker (or brighter, saturating) than the renderer's default."""
    cam, view = scene((0.0, -0.42, 0.36))
    base = render(cam, view).astype(float)
    rng = np.random.default_rng(5)
    img = np.clip(base * gain + rng.normal(0.0, 3.0, base.shape), 0, 255).astype(np.uint8)
    e = errors(cam, view, img)
    assert e["red"][1] == 7 and e["green"][1] == 3, e
    assert e["red"][0] < 0.3 and e["green"][0] < 0.3, e


def test_overlapping_predicted_discs_are_flagged_both_ways():
    from viscut.controller.vision.markers import overlapping

    c = np.array([[100.0, 100.0], [112.0, 100.0], [300.0, 300.0], [np.nan, np.nan], [300.0, 330.0]])
    r = np.array([6.0, 6.0, 5.0, 5.0, 5.0])
    # 12 px apart with radii 6 + 6: touching discs -> both flagged; 30 px apart with 5 + 5: not
    np.testing.assert_array_equal(overlapping(c, r), [True, True, False, False, False])
    # the margin scales the radii: at 1.0 and no padding, discs 12 px apart with radii 5.9 are clear
    assert not overlapping(c[:2], [5.9, 5.9], margin=1.0, pad_px=0.0).any()
    with pytest.raises(ValueError, match="same length"):
        overlapping(c, r[:2])


def test_noise_bank_is_the_per_pixel_noise_at_a_random_window():
    """NoiseBank.apply(img) == clip(img + rint(sigma z), 0, 255) for the window its offsets pick
    (the saturating uint8 arithmetic is exact), with add_noise's statistics per frame, and
    successive frames get different windows."""
    from viscut.plant.render import NoiseBank, add_noise

    img = np.full((48, 64, 3), 120, np.uint8)
    img[:6] = 252
    img[6:12] = 2
    bank = NoiseBank(img.shape, 3.0, np.random.default_rng(0))
    field = bank._pos.astype(int) - bank._neg.astype(int)
    rng = np.random.default_rng(5)
    oy, ox = np.random.default_rng(5).integers(0, (48, 64))
    a = bank.apply(img, rng)
    assert np.array_equal(a, np.clip(img + field[oy : oy + 48, ox : ox + 64], 0, 255).astype(np.uint8))
    b = bank.apply(img, rng)
    assert not np.array_equal(a, b)
    # per-frame statistics as add_noise's (grey 120, far from the clipping bounds)
    big = np.full((480, 640, 3), 120, np.uint8)
    nb = NoiseBank(big.shape, 2.0, np.random.default_rng(1))
    d1 = nb.apply(big, np.random.default_rng(2)).astype(float) - 120
    d2 = add_noise(big, 2.0, np.random.default_rng(3)).astype(float) - 120
    assert abs(d1.mean()) < 0.01 and abs(d1.std() - d2.std()) < 0.01
    assert abs(np.mean(d1 == 0) - np.mean(d2 == 0)) < 0.005  # the same rounded distribution


def test_windowed_detection_equals_whole_frame_and_flags_a_cut_blob():
    """Issue #14: detection in windows around predictions finds what the whole frame finds
    there (same centroids to the bit), ignores blobs outside every window, and says so when a
    window cuts a blob; the numba centroid equals its numpy reference."""
    from viscut.controller.vision import markers as mk

    cam, view = scene((0.0, -0.42, 0.36))
    img = render(cam, view, noise_sigma=4.0, rng=np.random.default_rng(5))
    cv2.circle(img, (60, 60), 6, (30, 20, 210), -1)  # a marker-sized red blob outside every window
    full = detect(img)
    truth = np.vstack([cam.project(view.knife_markers)[0], cam.project(view.feature_centres)[0]])
    win = np.column_stack([truth - 20.0, truth + 20.0])
    part = detect(img, windows=win)
    assert not part.clipped

    def rows(p):
        return p[np.lexsort(p.T[::-1])]

    for col, n in (("green", 3), ("red", 7)):
        got = rows(part.points(col))
        assert len(got) == n
        ref = full.points(col)
        near = ref[np.linalg.norm(ref - np.array([60.0, 60.0]), axis=1) > 10]  # the full frame also has the blob
        assert len(ref) == len(near) + (col == "red")
        np.testing.assert_array_equal(got, rows(near))
    cut = win.copy()
    cut[0, 0] = truth[0, 0] - 1.0  # the window's left edge through the first knife marker
    only = detect(img, windows=cut[:1])
    assert only.clipped
    # colour, shape and sub-pixel centroid of every blob: the numba kernel against the
    # OpenCV/numpy reference (masks by cv2.dilate/erode, cv2.moments, the numpy centroid)
    seen = []
    real = mk.blob_features

    def both(im, cls, lab, stats, ox, oy, rx0, ry0, rx1, ry1, ncol, pad, refine, out):
        real(im, cls, lab, stats, ox, oy, rx0, ry0, rx1, ry1, ncol, pad, refine, out)
        seen.append(
            (out.copy(), _blob_features_ref(im, cls, lab, stats, ox, oy, (rx0, ry0, rx1, ry1), ncol, pad, refine))
        )

    mk.blob_features = both
    try:
        detect(img)
        detect(img, windows=win)
        edge = img.copy()
        cv2.circle(edge, (2, 240), 6, (30, 20, 210), -1)  # a blob cut by the image border
        detect(edge)
    finally:
        mk.blob_features = real
    got = np.vstack([a for a, _ in seen])
    ref = np.vstack([b for _, b in seen])
    assert len(got) >= 12 and got[:, 3].sum() >= 10
    np.testing.assert_array_equal(got[:, [0, 3]], ref[:, [0, 3]])  # colour, refined
    np.testing.assert_allclose(got[:, 1:3], ref[:, 1:3], rtol=1e-12)  # elongation, fill
    np.testing.assert_allclose(got[:, 4:], ref[:, 4:], rtol=0, atol=1e-9)  # centroid (px)


def test_triangle_rasteriser_tiles_like_opencv():
    """The numba rasteriser of the object's triangles (issue #14) against cv2.fillConvexPoly
    on a deformed triangulated grid: no pixel inside the grid left unfilled (neighbours tile),
    nothing filled outside what OpenCV fills, the two differing only within a pixel of the
    grid's outline; and later triangles over earlier ones (painter's order)."""
    from viscut.plant._raster import fill_triangles

    rng = np.random.default_rng(0)
    n = 16
    xs, ys = np.meshgrid(np.linspace(100, 500, n), np.linspace(100, 380, n))
    P = np.stack([xs, ys], -1) + rng.normal(0, 3, (n, n, 2))
    tris = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = P[i, j], P[i, j + 1], P[i + 1, j + 1], P[i + 1, j]
            tris += [[a, b, c], [a, c, d]] if (i + j) % 2 else [[a, c, b], [a, d, c]]  # both windings
    tri = np.round(np.array(tris) * 16).astype(np.int32)
    col = np.full((len(tri), 3), 200, np.uint8)
    mine = np.zeros((480, 640, 3), np.uint8)
    ref = mine.copy()
    fill_triangles(mine, tri, col, np.arange(len(tri)), 4)
    for t in tri:
        cv2.fillConvexPoly(ref, t, (200, 200, 200), cv2.LINE_8, 4)
    a, b = mine[..., 0] > 0, ref[..., 0] > 0
    inner = cv2.erode(b.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert not np.any(inner & ~a) and not np.any(a & ~b)
    assert (b & ~a).sum() < 0.02 * b.sum()
    # painter's order: a second triangle drawn over the first wins where they overlap
    img = np.zeros((60, 60, 3), np.uint8)
    two = np.array([[[5, 5], [50, 5], [5, 50]], [[10, 10], [55, 10], [10, 55]]], np.int32) * 16
    fill_triangles(img, two, np.array([[255, 0, 0], [0, 255, 0]], np.uint8), np.array([0, 1]), 4)
    assert tuple(img[20, 20]) == (0, 255, 0) and tuple(img[7, 7]) == (255, 0, 0)
    # one pixel: its centre (integer coordinates) inside
    img[:] = 0
    fill_triangles(
        img, np.array([[[19, 19], [22, 19], [19, 22]]], np.int32), np.array([[9, 9, 9]], np.uint8), np.array([0]), 0
    )
    assert np.argwhere(img[..., 0] > 0).tolist() == [
        [19, 19],
        [19, 20],
        [19, 21],
        [19, 22],
        [20, 19],
        [20, 20],
        [20, 21],
        [21, 19],
        [21, 20],
        [22, 19],
    ]


def test_a_marker_in_front_of_another_colour_is_measured_whole():
    """The rule of ``overlapping`` with depths: a green knife marker passing in front of a red
    feature marker stays measured (its centroid unbiased, rendered and detected), the red one
    behind is flagged; two markers of one colour are both flagged (their blobs merge)."""
    import dataclasses

    from viscut.controller.vision.markers import overlapping

    cam, view = scene((0.0, -0.42, 0.36))
    C = cam.T_world_cam[:3, 3]
    f = view.feature_centres[3]
    ray = f - C
    # a knife marker at 70 % of the way to feature 3, moved sideways by half its image radius
    side = np.cross(ray, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    km = view.knife_markers.copy()
    km[0] = C + 0.7 * ray + side * 0.004
    v2 = dataclasses.replace(view, knife_markers=km)
    img = render(cam, v2)
    uv_k = cam.project(km)[0]
    uv_f = cam.project(view.feature_centres)[0]
    zk = (km - C) @ cam.T_world_cam[:3, 2]
    zf = (view.feature_centres - C) @ cam.T_world_cam[:3, 2]
    rk = 600.0 * view.knife_radius / zk
    rf = 600.0 * view.feature_radius / zf
    assert np.linalg.norm(uv_k[0] - uv_f[3]) < rk[0] + rf[3]  # the discs do overlap in the image
    green = detect(img).points("green")
    err = np.linalg.norm(green - uv_k[0], axis=1).min()
    assert err < 0.3, err  # the front marker is whole: its centroid is where it projects
    centres = np.vstack([uv_k, uv_f])
    radii = np.concatenate([rk, rf])
    h = overlapping(centres, radii, depths=np.concatenate([zk, zf]), colours=[0, 0, 0] + [1] * len(zf))
    assert not h[0] and h[3 + 3] and h.sum() == 1  # only the red one behind
    assert overlapping(centres, radii)[[0, 6]].all()  # without depths: both, as before
    # one colour: the nearer is flagged too
    h1 = overlapping(centres[[0, 6]], radii[[0, 6]], depths=[zk[0], zf[3]], colours=[1, 1])
    assert h1.all()
    with pytest.raises(ValueError, match="one value per marker"):
        overlapping(centres, radii, depths=[1.0], colours=[0])


def test_knife_markers_beside_the_objects_edge_are_measured_without_bias():
    """Green knife markers at random places over the object and the dark background, seen
    from high above: detected centroids within 0.2 px of the projected centres (p95 0.14 px,
    max 0.18). The coverage refinement with one background colour and no check of the pixel
    colours gave p95 0.56 px and max 0.92 px (the object's yellow beside a marker weighed as
    marker), which the controller turned into millimetres of depth from such cameras."""
    import dataclasses

    cam, view = scene((0.25, -0.20, 0.65))
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(40):
        km = view.knife_markers + rng.normal(0, 0.02, 3) * [1, 1, 0.5]
        img = render(cam, dataclasses.replace(view, knife_markers=km))
        uv = cam.project(km)[0]
        g = detect(img).points("green")
        if len(g) < 3:
            continue  # two merged: the controller's overlap test drops those
        d = np.linalg.norm(uv[:, None] - g[None], axis=2)
        errs.append(np.linalg.norm(g[d.argmin(axis=1)] - uv, axis=1))
    errs = np.concatenate(errs)
    assert len(errs) >= 90
    assert np.percentile(errs, 95) < 0.2 and errs.max() < 0.3, (np.percentile(errs, 95), errs.max())


def test_a_marker_cut_by_the_image_border_is_not_a_detection():
    """A disc the border cuts in half has its centroid 2.5 px inside the true centre; it is
    rejected (``rejected["border"]``), and the same disc inside the image is found at its centre."""
    img = np.full((120, 160, 3), 90, np.uint8)
    cv2.circle(img, (0, 60), 6, (30, 20, 210), -1)  # half outside the left border
    cv2.circle(img, (80, 60), 6, (30, 20, 210), -1)
    d = detect(img)
    pts = d.points("red")
    assert len(pts) == 1 and np.allclose(pts[0], (80, 60), atol=0.3), pts
    assert d.rejected["red"]["border"] == 1


def test_disc_shapes_are_the_projected_discs_and_thin_discs_side_by_side_do_not_overlap():
    """disc_shapes gives each flat disc's image ellipse: its extent along any image direction
    matches the projected circle's (sampled, within 2 %). Two markers 24 mm apart on a table,
    one behind the other, seen from 10 deg above it are 4.2 px apart in the image with 3 px
    radii: as discs they would touch, as the thin ellipses they are (0.5 px across) they do
    not."""
    from viscut.camera import intrinsic_matrix, project
    from viscut.controller.vision.markers import disc_shapes, overlapping

    K = intrinsic_matrix(600.0, 600.0, 320.0, 240.0)
    el = np.radians(10.0)
    # camera frame: the table's normal tilted 80 deg from the optical axis
    n = np.array([0.0, -np.cos(el), -np.sin(el)])
    t = np.array([0.0, np.sin(el), -np.cos(el)])  # along the table, away from the camera
    X = np.array([[0.0, 0.0, 0.6], [0.0, 0.0, 0.6] + 0.024 * t])
    r = 0.003
    S = disc_shapes(K, X, np.tile(n, (2, 1)), r)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    phi = np.linspace(0, 2 * np.pi, 721)
    for i in range(2):
        ring = X[i] + r * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)
        uv = project(K @ np.hstack([np.eye(3), np.zeros((3, 1))]), ring)[0]
        c = project(K @ np.hstack([np.eye(3), np.zeros((3, 1))]), X[i : i + 1])[0][0]
        for ang in np.linspace(0, np.pi, 7):
            u = np.array([np.cos(ang), np.sin(ang)])
            ext = np.max((uv - c) @ u)
            assert abs(np.sqrt(u @ S[i] @ u) / ext - 1) < 0.02, (i, ang)
    cen = project(K @ np.hstack([np.eye(3), np.zeros((3, 1))]), X)[0]
    rad = np.full(2, 600.0 * r / 0.6)
    assert np.linalg.norm(cen[1] - cen[0]) < 1.2 * rad.sum() + 1.0  # as discs: touching
    assert overlapping(cen, rad).all()
    assert not overlapping(cen, rad, shapes=S).any()
    round_ = np.full((2, 2, 2), np.nan)  # NaN shapes: the radii, as without shapes
    assert overlapping(cen, rad, shapes=round_).all()


def test_a_lens_moves_the_detected_centres_where_opencv_projects_them():
    """Rendered through a lens (k1 -0.2, k2 0.05, small tangential terms) with the markers
    150-300 px from the image centre: the detected centroids are OpenCV's projectPoints of
    the marker centres (an independent lens model) within 0.2 px, though the lens moves them
    by 2 px and more from the pinhole's; undistorted, they are the pinhole's points."""
    dist = np.array([-0.2, 0.05, 0.0008, -0.0005, 0.0])
    cam0, view = scene((0.12, -0.42, 0.30))
    T = look_at((0.12, -0.42, 0.30), (0.16, 0.0, 0.13), (0, 0, 1))  # the markers low left in the image
    cam = Camera(K, T, 640, 480, dist)
    pin = Camera(K, T, 640, 480)
    d = detect(render(cam, view))
    T_cw = cam.T_cam_world
    rvec = cv2.Rodrigues(T_cw[:3, :3])[0]
    for col, X in (("red", view.feature_centres), ("green", view.knife_markers)):
        ref = cv2.projectPoints(np.asarray(X, float), rvec, T_cw[:3, 3], K, dist)[0].reshape(-1, 2)
        ideal = pin.project(X)[0]
        r = np.linalg.norm(ideal - K[:2, 2], axis=1)
        assert r.min() > 150 and r.max() < 320, r
        found = d.points(col)
        assert len(found) == len(X), (col, len(found))
        near = np.linalg.norm(ref[:, None] - found[None], axis=2).min(axis=1)
        assert near.max() < 0.2, (col, near)
        assert np.linalg.norm(ideal - ref, axis=1).min() > 2.0
        und = cam.undistort(found)
        assert np.linalg.norm(ideal[:, None] - und[None], axis=2).min(axis=1).max() < 0.25


def test_markers_too_thin_for_the_opening_are_found_by_the_small_marker_detector():
    """From 0.70 m away and 0.20 m high the 3 mm feature discs image as ellipses about 1 px
    across (semi-minor axis 0.54 px, 4.2 px of area): the default detector's 3x3 opening
    erases every one of them, the detector made for that size (no opening, half the expected
    area) finds all seven within 0.35 px of their projected centres (achieved 0.28-0.30 px,
    with and without 5 grey levels of noise) and still the three knife markers. From the
    default camera the default detector is the one made for the markers."""
    from viscut.controller.vision.markers import DetectorConfig, detector_for, disc_shapes

    def made_for(cam, view):
        T = cam.T_cam_world
        Xc = view.feature_centres @ T[:3, :3].T + T[:3, 3]
        S = disc_shapes(cam.K, Xc, np.tile(T[:3, 2], (len(Xc), 1)), 0.003)
        lam = np.linalg.eigvalsh(S)
        minor = np.sqrt(lam[:, 0])
        return detector_for(float(minor.min()), float((np.pi * minor * np.sqrt(lam[:, 1])).min()), "red")

    cam, view = scene((0.0, -0.42, 0.36))
    assert made_for(cam, view) == DetectorConfig()
    cam, view = scene((0.0, -0.70, 0.20))
    small = made_for(cam, view)
    assert small.small_colours == ("red",) and 2.0 <= small.small_min_area <= 4.0
    truth = cam.project(view.feature_centres)[0]
    rng = np.random.default_rng(1)
    for noise in (0.0, 5.0):
        img = render(cam, view, noise_sigma=noise, rng=rng)
        assert len(detect(img).points("red")) == 0
        d = detect(img, small)
        found = d.points("red")
        assert len(found) == 7 and len(d.points("green")) == 3
        assert np.linalg.norm(truth[:, None] - found[None], axis=2).min(axis=1).max() < 0.35

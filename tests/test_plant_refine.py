"""A plant finer than the controller's model (``object.plant_refine``): the same material
resolved finer, the markers embedded in both meshes, and a closed loop that cuts on it."""

from __future__ import annotations

import numpy as np
import pytest

from viscut.cli import main
from viscut.scenario import default_scenario
from viscut.sim import build_world, make_plant_object
from tests.conftest import load, run_cli, sets


def _world(refine: int, model: str = "springs"):
    s = default_scenario()
    return build_world(
        s.model_copy(update={"object": s.object.model_copy(update={"plant_refine": refine, "model": model})})
    )


def _sag(w) -> float:
    """Mean settled sag (m) of the feature markers of the plant of ``w``."""
    obj = make_plant_object(w, np.random.default_rng(0))
    obj.settle(None, 0.0)
    return float(np.mean(w.feat_rest[:, 2] - w.plant_feat_embed.positions(w.plant_mesh, obj.node_pos)[:, 2]))


def test_the_default_plant_is_the_models_own_mesh():
    w = _world(1)
    assert w.plant_mesh is w.mesh and w.plant_feat_embed is w.feat_embed


def test_a_finer_plant_embeds_the_same_markers_at_rest():
    w = _world(2)
    assert w.plant_mesh.n_nodes > 6 * w.mesh.n_nodes
    np.testing.assert_allclose(
        w.plant_feat_embed.positions(w.plant_mesh, w.plant_mesh.node_rest), w.feat_rest, atol=1e-12
    )
    np.testing.assert_allclose(
        w.plant_feat_surface.positions(w.plant_mesh, w.plant_mesh.node_rest), w.feat_rest, atol=1e-12
    )


def test_the_spring_plants_sag_converges_under_refinement():
    """The springs are softened by the refinement (a lattice's modulus is about k / spacing),
    so the refined plants are one material: their sag converges, each refinement changing it
    less than the one before, and stays within 5 % of the model's lattice. (Without the
    scaling, refining by 2 would halve the sag.)"""
    s1, s2, s3 = (_sag(_world(r)) for r in (1, 2, 3))
    print(s1 * 1e3, s2 * 1e3, s3 * 1e3)
    assert abs(s3 - s2) < 0.5 * abs(s2 - s1)
    assert abs(s2 - s1) < 0.05 * s1 and abs(s3 - s1) < 0.05 * s1


def test_the_fem_plants_sag_converges_under_refinement():
    """The FEM plant's material does not depend on the mesh: a finer mesh is softer (linear
    tetrahedra are too stiff on coarse meshes) and converges."""
    s1, s2 = (_sag(_world(r, "fem")) for r in (1, 2))
    print(s1 * 1e3, s2 * 1e3)
    assert s1 < s2 < 1.3 * s1


@pytest.mark.parametrize(
    "settings, line",
    [
        (
            ['object.mesh_file="cube.vtu"', "object.plant_refine=2"],
            "object.plant_refine: 2 needs the box lattice; with object.mesh_file",
        ),
        (["object.plant_refine=4", "object.max_nodes=20000"], "object.plant_refine: 4 gives the plant"),
        (["object.plant_refine=5"], "object.plant_refine"),
    ],
)
def test_a_refinement_it_cannot_run_is_refused(settings, line, tmp_path, capsys):
    import meshio

    from viscut.mesh import box_mesh

    m = box_mesh((0.16, 0.08, 0.04), 0.01)
    meshio.write(str(tmp_path / "cube.vtu"), meshio.Mesh(m.node_rest, [("tetra", m.tets)]))
    args = ["run", "--no-video", "--out", str(tmp_path / "r")]
    for a in settings:
        args += ["--set", a.replace("cube.vtu", str(tmp_path / "cube.vtu"))]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert line in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_the_controller_cuts_a_plant_twice_as_fine_as_its_model(tmp_path):
    """The short cut with the exact calibration given, the model on a 12 mm lattice and the
    plant on a 6 mm one (a coarser pair than the default's 8 / 4 mm, for the tests' time)."""
    extra = ["object.plant_refine=2", "object.spacing=0.012", 'calibration.mode="given"']
    r = run_cli("run", "--no-video", "--preset", "exact", "--out", str(tmp_path / "r"), *sets(extra))
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "r")
    print(m["cut"]["depth_error_mm"]["rms"], m["cut"]["path_deviation_mm"]["rms"])
    assert m["status"] == "completed"
    assert m["cut"]["depth_error_mm"]["rms"] < 0.45 and m["cut"]["path_deviation_mm"]["rms"] < 0.35
    assert 39.0 < m["cut"]["length_mm"] < 42.0

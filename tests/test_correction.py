"""The in-cut model correction (viscut.controller.correction): a Gaussian-process estimate of
the predictor's error field from the feature markers' image residuals, against a known field."""

from __future__ import annotations

import numpy as np
import pytest

from viscut.camera import project
from viscut.controller.correction import FeatureCorrection
from viscut.scenario import default_scenario
from viscut.sim import build_world


@pytest.fixture(scope="module")
def geometry():
    w = build_world(default_scenario("exact"))
    c = w.controller_setup
    rest = c.mesh.node_rest
    feat = c.feat_embed.positions(c.mesh, rest)
    path = c.traj_embed.positions(c.mesh, rest)
    M_o = w.camera.M(w.T_world_obj)
    return feat, path, M_o


def _field(x: np.ndarray) -> np.ndarray:
    """A smooth error field (m): a shift across the path that grows along it, and a sag."""
    return np.column_stack([1e-4 + 0 * x[:, 0], 2e-4 + 3e-3 * x[:, 0], -1e-4 + 0 * x[:, 0]])


def test_the_correction_recovers_a_smooth_error_field_at_the_path(geometry):
    """The model's markers are off the object's by a smooth field: the correction, from the
    image residuals alone, takes most of the field's part across the path off the path."""
    feat, path, M_o = geometry
    corr = FeatureCorrection(feat, path, sd=5e-4, length=0.03)
    f_model = feat + np.array([0.0, 0.0, 0.001])  # the model's markers, a sagged top
    uv = project(M_o, f_model + _field(feat))[0]  # where the camera sees the object's
    assert corr.update(M_o, f_model, uv, np.ones(len(feat), bool), sigma_px=0.05)
    assert corr.seen.all()
    # the residuals are explained in the image: the corrected markers project onto the detections
    assert np.abs(project(M_o, f_model + corr.at_features)[0] - uv).max() < 0.1
    # at the path, in the middle of the markers' spread, what the camera can see of the field
    # (one camera does not see along its rays): the path's image with the correction against
    # its image with the true field
    inner = np.abs(path[:, 0]) < 0.035
    p_true = project(M_o, path + _field(path))[0][inner]
    miss0 = np.linalg.norm(project(M_o, path)[0][inner] - p_true, axis=1)
    miss = np.linalg.norm(project(M_o, path + corr.at_path)[0][inner] - p_true, axis=1)
    assert np.sqrt(np.mean(miss**2)) < 0.3 * np.sqrt(np.mean(miss0**2))
    # across the path: nothing along the normals or the tangents is left
    tan = np.gradient(path, axis=0)
    nrm = np.tile([0.0, 0.1, 1.0], (len(path), 1))
    d = corr.across_path(nrm, tan)
    assert np.abs(np.sum(d * tan, axis=1)).max() < 1e-12 and np.abs(np.sum(d * nrm, axis=1)).max() < 1e-12
    assert np.abs(d).max() > 1e-5


def test_a_detection_the_prior_cannot_explain_is_left_out(geometry):
    """One marker 6 px off (a centroid the knife biased): it is gated out, and the correction
    is the one the other markers give."""
    feat, path, M_o = geometry
    uv = project(M_o, feat + _field(feat))[0]
    vis = np.ones(len(feat), bool)
    clean = FeatureCorrection(feat, path, 5e-4, 0.03)
    clean.update(M_o, feat, np.where(np.arange(len(feat))[:, None] == 2, np.nan, uv), vis, 0.05)
    bad = uv.copy()
    bad[2] += [6.0, -4.0]
    corr = FeatureCorrection(feat, path, 5e-4, 0.03)
    corr.update(M_o, feat, bad, vis, 0.05)
    assert not corr.seen[2] and corr.seen.sum() == len(feat) - 1
    assert np.allclose(corr.at_path, clean.at_path, atol=1e-12)


def test_too_few_markers_hold_the_last_correction(geometry):
    feat, path, M_o = geometry
    uv = project(M_o, feat + _field(feat))[0]
    corr = FeatureCorrection(feat, path, 5e-4, 0.03)
    corr.update(M_o, feat, uv, np.ones(len(feat), bool), 0.05)
    held = corr.at_path.copy()
    one = np.zeros(len(feat), bool)
    one[0] = True
    assert not corr.update(M_o, feat, uv + 3.0, one, 0.05)
    assert np.array_equal(corr.at_path, held)
    corr.reset()
    assert not corr.at_path.any() and not corr.seen.any()
    with pytest.raises(ValueError, match="sd and length"):
        FeatureCorrection(feat, path, 0.0, 0.03)

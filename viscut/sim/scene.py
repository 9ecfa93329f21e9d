"""What the simulated camera sees of the plant: the object's surface, its feature markers,
the blade and the knife markers, in the world frame, for the renderer."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from viscut.plant.render import SceneView
from viscut.sim.world import World

Array = NDArray[np.float64]

__all__ = ["scene_view", "frame_view"]


def scene_view(
    w: World, node_pos_obj: Array, T_world_knife: Array | None, hidden: NDArray[np.bool_] | None = None
) -> SceneView:
    """What the camera sees: object surface, feature discs (minus ``hidden`` ones), blade and
    knife markers, in the world frame."""
    T = w.T_world_obj
    R, p = T[:3, :3], T[:3, 3]
    pts = node_pos_obj @ R.T + p
    fc = w.plant_feat_surface.positions(w.plant_mesh, node_pos_obj) @ R.T + p
    fn = w.plant_feat_surface.normals(w.plant_mesh, node_pos_obj) @ R.T
    if hidden is not None:
        fc, fn = fc[~hidden], fn[~hidden]
    s = w.scenario
    blade = km = None
    if T_world_knife is not None:
        c = w.blade.corners()
        blade = c @ T_world_knife[:3, :3].T + T_world_knife[:3, 3]
        km = w.arm.markers_knife @ T_world_knife[:3, :3].T + T_world_knife[:3, 3]
    return SceneView(pts, w.plant_mesh.surf_tris, fc, fn, s.object.markers.radius, blade, km, s.knife.marker_radius)


def frame_view(w, scene: tuple) -> SceneView:
    """The camera's view of one frame from what the loop drew at the capture: ``scene`` =
    (node positions F_o, knife pose T_world_knife, hidden feature markers or None, hidden
    knife markers or None, feature-marker centre jitter (px, one row per shown marker) or
    None, knife-marker jitter (3, 2) or None)."""
    node_pos, T_wk, hidden, khidden, fj, kj = scene
    view = scene_view(w, node_pos, T_wk, hidden)
    view.feature_jitter, view.knife_jitter = fj, kj
    if khidden is not None and view.knife_markers is not None:
        view.knife_markers = view.knife_markers[~khidden]
        if view.knife_jitter is not None:
            view.knife_jitter = view.knife_jitter[~khidden]
    return view

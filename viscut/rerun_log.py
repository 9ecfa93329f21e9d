"""Optional Rerun recording of a run (``viscut run --rerun out.rrd``; needs ``viscut[rerun]``).

Logs, over simulated time: the camera image with the desired and detected markers, and at
the end the scalar signals (image errors, theta_hat, cut depth) and the object's final mesh
and the cut record in 3D. API as of rerun-sdk 0.41 (``rr.set_time(..., duration=)``,
``rr.Scalars``).
"""

from __future__ import annotations

import numpy as np


class RerunLogger:
    def __init__(self, path: str):
        import rerun as rr

        self.rr = rr
        rr.init("viscut", spawn=False)
        rr.save(path)

    def __call__(self, t, img, y_d, knife_uv, feat_uv, path_uv) -> None:
        rr = self.rr
        rr.set_time("sim_time", duration=float(t))
        rr.log("camera/image", rr.Image(np.ascontiguousarray(img[:, :, ::-1])).compress(jpeg_quality=85))
        rr.log("camera/desired", rr.Points2D(np.asarray(y_d).reshape(3, 2), colors=[0, 60, 255], radii=6))
        det = np.concatenate([np.asarray(knife_uv), np.asarray(feat_uv)])
        det = det[np.all(np.isfinite(det), axis=1)]
        rr.log("camera/detected", rr.Points2D(det, colors=[255, 255, 255], radii=2))

    def finish(self, rec) -> None:
        rr = self.rr
        t = np.asarray(rec.t)
        e = np.asarray(rec.y) - np.asarray(rec.y_d)
        step = max(len(t) // 2000, 1)
        for k in range(0, len(t), step):
            rr.set_time("sim_time", duration=float(t[k]))
            rr.log("errors/image_px", rr.Scalars(e[k]))
        for tv, th in zip(rec.frames.t_vis, rec.frames.theta):
            rr.set_time("sim_time", duration=float(tv))
            rr.log("estimate/theta", rr.Scalars(np.asarray(th)))
        w = rec.world
        c = rec.controller
        T_wo = c.belief.T_world_obj
        pos = c.pred.obj.node_pos @ T_wo[:3, :3].T + T_wo[:3, 3]
        rr.log(
            "world/object_predicted", rr.Mesh3D(vertex_positions=pos, triangle_indices=w.mesh.surf_tris), static=True
        )
        if rec.obj.cut_material:
            rr.log("world/cut_material", rr.LineStrips3D([np.asarray(rec.obj.cut_material)]), static=True)

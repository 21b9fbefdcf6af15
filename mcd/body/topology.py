"""Maps between the topologies of one body model (its resolutions, e.g. Anny full and low).

Both models share the rest frame and the parameters, so a vertex of one is a fixed point of the
other's rest surface. Shapes: V vertices of the source model, Vf of the fit (target) model, M rows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import torch

from mcd.body.base import BodyModel
from mcd.geometry.mesh import face_normals
from mcd.geometry.raycast import build_o3d_scene
from mcd.tolerances import EPS_LENGTH

__all__ = ["SurfaceMap"]


@dataclass
class SurfaceMap:
    """Vertices of the input model as points on the fit model's surface: each is the barycentric
    point of the nearest rest triangle of the fit model plus its offset along that triangle's normal.

    tri: (V, 3) long fit-model vertices of the carrying triangle; bary: (V, 3) barycentric weights;
    offset: (V,) distance along the triangle's unit normal, or None when the models are the same.
    """

    tri: torch.Tensor
    bary: torch.Tensor
    offset: torch.Tensor | None

    @staticmethod
    def build(model: BodyModel, fit: BodyModel) -> "SurfaceMap":
        """The map of ``model``'s vertices onto ``fit`` (the identity when they are the same model)."""
        dt = fit.dtype
        if fit is model:
            V = model.num_vertices
            bary = torch.zeros(V, 3, dtype=dt)
            bary[:, 0] = 1.0
            return SurfaceMap(torch.arange(V)[:, None].expand(V, 3), bary, None)
        with torch.no_grad():
            rest = model(model.default_params(1)).vertices[0].double().cpu().numpy()
            rest_fit = fit(fit.default_params(1)).vertices[0].double().cpu().numpy()
        faces = fit.faces.cpu().numpy()
        near = build_o3d_scene(rest_fit, faces).compute_closest_points(o3d.core.Tensor(rest.astype(np.float32)))
        fid = near["primitive_ids"].numpy().astype(np.int64)
        uv = near["primitive_uvs"].numpy().astype(np.float64)
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        tri = faces[fid]
        foot = (bary[:, :, None] * rest_fit[tri]).sum(1)
        offset = ((rest - foot) * face_normals(rest_fit, faces)[fid]).sum(1)
        return SurfaceMap(torch.as_tensor(tri), torch.as_tensor(bary, dtype=dt), torch.as_tensor(offset, dtype=dt))

    def points(self, vertices: torch.Tensor, frame: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """(M, 3) positions of input vertices ids (M,) on the fit bodies vertices (B, Vf, 3), rows frame (M,)."""
        corners = vertices[frame[:, None], self.tri[ids]]  # (M, 3, 3)
        p = (self.bary[ids, :, None] * corners).sum(1)
        if self.offset is None:
            return p
        n = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=-1)
        return p + self.offset[ids, None] * n / n.norm(dim=-1, keepdim=True).clamp(min=EPS_LENGTH**2)

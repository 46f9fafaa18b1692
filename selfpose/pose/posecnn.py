"""6DPoseCNN (paper Fig. 3): per-pixel colour features (CNN) and per-point geometry
(RandLA-Net) fused per point, with no global feature; per-point heads for rotation,
translation, confidence and target/background segmentation; an iterative refiner.

Frames: input points are in the camera frame (metres); predicted poses are
``T_cam_obj``. Inside the net points are centred on their mean and divided by their
RMS radius (scale equivariance); offsets are scaled back to metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn

from selfpose.config import PoseModelConfig
from selfpose.io.models import mesh_diameter
from selfpose.pose.cnn import RGBFeatureNet
from selfpose.pose.layers import (
    PointMLP,
    axis_angle_to_rotation,
    compose_pose,
    invert_pose,
    masked_max,
    masked_mean,
    quaternion_to_rotation,
    sample_pixel_features,
)
from selfpose.pose.randla import RandLANet


@dataclass
class PointPoseOutput:
    """Per-point predictions for a batch of crops (B crops, N points each).

    R (B, N, 3, 3) rotation, t (B, N, 3) translation (metres, camera frame) of the object
    as predicted from each point; conf (B, N) in (0, 1); seg_logit (B, N) (target vs
    background; None for the baseline); colour (B, N, C) per-point colour features."""

    R: Tensor
    t: Tensor
    conf: Tensor
    seg_logit: Tensor | None
    colour: Tensor


def normalise_points(points: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Centre (B, 1, 3) and RMS scale (B, 1, 1) of the valid points; returns (xyz_n, centre, scale)."""
    centre = masked_mean(points, mask[..., None], dim=1)[:, None, :]
    r2 = masked_mean(((points - centre) ** 2).sum(-1), mask, dim=1)
    scale = r2.sqrt().clamp_min(0.01)[:, None, None]
    return (points - centre) / scale, centre, scale


def _select(x: Tensor, obj_index: Tensor, width: int) -> Tensor:
    """Pick object ``obj_index`` (B,) out of per-object heads x (B, N, n_obj * width)."""
    B, N, _ = x.shape
    x = x.reshape(B, N, -1, width)
    return x[torch.arange(B), :, obj_index]


class PointHeads(nn.Module):
    """Per-object per-point heads: quaternion (4), offset (3), confidence (1), optional segmentation (1)."""

    def __init__(self, cin: int, n_objects: int, segmentation: bool) -> None:
        super().__init__()
        self.rot = nn.Linear(cin, 4 * n_objects)
        self.off = nn.Linear(cin, 3 * n_objects)
        self.conf = nn.Linear(cin, n_objects)
        self.seg = nn.Linear(cin, n_objects) if segmentation else None
        with torch.no_grad():
            self.rot.bias.copy_(torch.tensor([1.0, 0, 0, 0]).repeat(n_objects))
            self.off.weight.mul_(0.1)

    def forward(
        self, f: Tensor, obj_index: Tensor, points: Tensor, scale: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        q = _select(self.rot(f), obj_index, 4)
        R = quaternion_to_rotation(q)
        t = points + _select(self.off(f), obj_index, 3) * scale
        conf = torch.sigmoid(_select(self.conf(f), obj_index, 1)[..., 0])
        seg = _select(self.seg(f), obj_index, 1)[..., 0] if self.seg is not None else None
        return R, t, conf, seg


class PoseCNN6D(nn.Module):
    """6DPoseCNN. forward(rgb (B,3,S,S) in [0,1], points (B,N,3) m camera frame,
    pix (B,N,2) long crop pixel (row, col) of each point, mask (B,N) bool valid,
    obj_index (B,) long) -> :class:`PointPoseOutput`."""

    has_segmentation = True

    def __init__(self, cfg: PoseModelConfig, n_objects: int) -> None:
        super().__init__()
        self.cfg, self.n_objects = cfg, n_objects
        self.cnn = RGBFeatureNet(cfg.rgb_channels, cfg.rgb_widths)
        geo_out = 2 * cfg.randla_dims[0]
        self.randla = RandLANet(6, cfg.randla_dims, cfg.knn, cfg.decimation, geo_out)
        self.fusion = PointMLP(geo_out + cfg.rgb_channels, list(cfg.fusion_dims))
        self.heads = PointHeads(cfg.fusion_dims[-1], n_objects, segmentation=True)

    def forward(self, rgb: Tensor, points: Tensor, pix: Tensor, mask: Tensor, obj_index: Tensor) -> PointPoseOutput:
        colour = sample_pixel_features(self.cnn(rgb), pix // RGBFeatureNet.stride)
        raw_rgb = sample_pixel_features(rgb, pix)
        xyz, _, scale = normalise_points(points, mask)
        geo = self.randla(xyz, torch.cat([xyz, raw_rgb], dim=-1), mask)
        f = self.fusion(torch.cat([geo, colour], dim=-1))
        R, t, conf, seg = self.heads(f, obj_index, points, scale)
        return PointPoseOutput(R, t, conf, seg, colour)


def nearest_rotation(M: Tensor) -> Tensor:
    """The rotation nearest to each (B, 3, 3) matrix M in the Frobenius norm (SVD, with the
    determinant sign fixed so that no reflection comes out): (B, 3, 3)."""
    U, _, Vh = torch.linalg.svd(M)
    d = torch.linalg.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return U @ D @ Vh


def select_pose(
    out: PointPoseOutput, mask: Tensor, seg_threshold: float = 0.5, top_k: int = 1
) -> tuple[Tensor, Tensor, Tensor]:
    """The pose of the most confident points among those segmented as the target.

    ``top_k`` = 1 is DenseFusion's choice (the single most confident point's pose); for
    k > 1 the k most confident target points vote: their rotations averaged with
    confidence weights (chordal mean, projected onto SO(3) by SVD) and their translations
    likewise. Returns (T_cam_obj (B, 4, 4), confidence (B,) of the best point, target mask
    (B, N) bool); falls back to all valid points where none is segmented as target."""
    if out.seg_logit is not None:
        target = mask & (torch.sigmoid(out.seg_logit) > seg_threshold)
        none = target.sum(1) == 0
        target = torch.where(none[:, None], mask, target)
    else:
        target = mask
    score = out.conf.masked_fill(~target, -1.0)
    b = torch.arange(len(score))
    k = max(1, min(int(top_k), score.shape[1]))
    if k == 1:
        best = score.argmax(dim=1)
        return compose_pose(out.R[b, best], out.t[b, best]), out.conf[b, best], target
    top, idx = score.topk(k, dim=1)
    w = top.clamp_min(0.0) * (top > -1)
    w = torch.where(w.sum(1, keepdim=True) > 0, w, (top > -1).to(w.dtype))
    w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    R_k, t_k = out.R[b[:, None], idx], out.t[b[:, None], idx]
    R = nearest_rotation((w[..., None, None] * R_k).sum(1))
    t = (w[..., None] * t_k).sum(1)
    return compose_pose(R, t), out.conf[b, idx[:, 0]], target


class IterativeRefiner(nn.Module):
    """A refiner applied repeatedly, forward(points, colour, target, T_est, obj_index) -> T_new,
    with a shared point encoder: the points moved into the estimated object frame and scaled,
    with their colour features (and ``extra_channels`` more per point), through a per-point
    MLP and max+mean pooling over the target. Subclasses implement :meth:`step`, which also
    returns the points' predicted model coordinates (B, N, 3) where the refiner makes them
    (None otherwise), for the training loss."""

    def step(self, points: Tensor, colour: Tensor, target: Tensor, T_est: Tensor, obj_index: Tensor
             ) -> tuple[Tensor, Tensor | None]:
        raise NotImplementedError

    def forward(self, points: Tensor, colour: Tensor, target: Tensor, T_est: Tensor, obj_index: Tensor) -> Tensor:
        return self.step(points, colour, target, T_est, obj_index)[0]

    def __init__(self, colour_channels: int, dims: tuple[int, int], extra_channels: int = 0) -> None:
        super().__init__()
        self.point_mlp = PointMLP(3 + extra_channels + colour_channels, list(dims))
        self.global_mlp = PointMLP(2 * dims[-1], [dims[-1]])

    def encode(self, p_obj: Tensor, colour: Tensor, target: Tensor, extra: Tensor | None = None
               ) -> tuple[Tensor, Tensor, Tensor]:
        """p_obj (B, N, 3) m object frame -> its scale (B, 1, 1) (mean target norm), per-point
        features (B, N, D) and pooled features (B, D)."""
        scale = masked_mean(p_obj.norm(dim=-1), target, dim=1).clamp_min(0.01)[:, None, None]
        x = [p_obj / scale] + ([extra] if extra is not None else []) + [colour]
        f = self.point_mlp(torch.cat(x, dim=-1))
        m = target[..., None]
        g = self.global_mlp(torch.cat([masked_max(f, m, 1), masked_mean(f, m, 1)], dim=-1))
        return scale, f, g

    def iterate(
        self, points: Tensor, colour: Tensor, target: Tensor, T_init: Tensor, obj_index: Tensor, n: int
    ) -> list[Tensor]:
        """``n`` refinement steps from T_init, each on the detached previous estimate; all estimates."""
        out, T = [], T_init
        for _ in range(n):
            T = self(points, colour, target, T.detach(), obj_index)
            out.append(T)
        return out


def to_object_frame(points: Tensor, T: Tensor) -> Tensor:
    """T^-1 p: points (B, N, 3) camera frame, T (B, 4, 4) T_cam_obj -> (B, N, 3) object frame."""
    return torch.einsum("bji,bnj->bni", T[:, :3, :3], points - T[:, None, :3, 3])


class PoseRefiner(IterativeRefiner):
    """Iterative refiner: points moved into the estimated object frame, T_est^-1 p, with their
    colour features, a shared MLP, masked max+mean pooling over target points, and a residual
    pose T_delta; the new estimate is T_est @ T_delta (DenseFusion's composition).

    forward(points (B,N,3), colour (B,N,C), target (B,N) bool, T_est (B,4,4), obj_index (B,))
    -> T_new (B, 4, 4)."""

    def __init__(self, colour_channels: int, dims: tuple[int, int], n_objects: int) -> None:
        super().__init__(colour_channels, dims)
        self.n_objects = n_objects
        self.rot = nn.Linear(dims[-1], 4 * n_objects)
        self.trans = nn.Linear(dims[-1], 3 * n_objects)
        with torch.no_grad():
            self.rot.weight.mul_(0.01)
            self.rot.bias.copy_(torch.tensor([1.0, 0, 0, 0]).repeat(n_objects))
            self.trans.weight.mul_(0.01)
            self.trans.bias.zero_()

    def step(self, points: Tensor, colour: Tensor, target: Tensor, T_est: Tensor, obj_index: Tensor
             ) -> tuple[Tensor, None]:
        scale, _, g = self.encode(to_object_frame(points, T_est), colour, target)
        b = torch.arange(len(obj_index))
        q = self.rot(g).reshape(len(g), -1, 4)[b, obj_index]
        dt = self.trans(g).reshape(len(g), -1, 3)[b, obj_index] * scale[:, 0]
        return T_est @ compose_pose(quaternion_to_rotation(q), dt), None


def weighted_kabsch(src: Tensor, dst: Tensor, w: Tensor) -> Tensor:
    """The rigid transform T (B, 4, 4) minimising sum_i w_i |R src_i + t - dst_i|^2 (Umeyama
    without scale, SVD). src, dst (B, N, 3); w (B, N) >= 0 (0 for points to ignore)."""
    wn = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    cs = (wn[..., None] * src).sum(1)
    cd = (wn[..., None] * dst).sum(1)
    # R maximises trace(R^T sum w (dst - cd)(src - cs)^T): the rotation nearest to that matrix
    R = nearest_rotation(torch.einsum("bn,bni,bnj->bij", wn, dst - cd[:, None], src - cs[:, None]))
    return compose_pose(R, cd - torch.einsum("bij,bj->bi", R, cs))


def weighted_point_to_plane(src: Tensor, dst: Tensor, normals: Tensor, w: Tensor, damping: float = 1e-6) -> Tensor:
    """One Gauss-Newton step of weighted point-to-plane alignment (Chen & Medioni 1992; Low
    2004's linearisation): the rigid transform T (B, 4, 4) minimising
    sum_i w_i (n_i . (R src_i + t - dst_i))^2 with R linearised about the identity, the
    rotation taken about the weighted centroid of src (for conditioning) and then made exact
    (Rodrigues). src, dst, normals (B, N, 3) (unit normals at dst); w (B, N) >= 0. The 6 x 6
    normal equations get ``damping`` x their mean diagonal (+1e-12) added, so motions the
    planes do not constrain (sliding along a flat patch) stay near zero. Differentiable."""
    wn = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    c = (wn[..., None] * src).sum(1, keepdim=True)
    s = (src - c).double()
    n, wd = normals.double(), wn.double()
    A = torch.cat([torch.cross(s, n, dim=-1), n], dim=-1)  # (B, N, 6): d residual / d (omega, v)
    b = ((dst.double() - src.double()) * n).sum(-1)  # (B, N): the signed point-to-plane gaps
    H = torch.einsum("bn,bni,bnj->bij", wd, A, A)
    g = torch.einsum("bn,bni,bn->bi", wd, A, b)
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    H = H + (damping * H.diagonal(dim1=1, dim2=2).mean(-1)[:, None, None] + 1e-12) * eye
    x = torch.linalg.solve(H, g).to(src.dtype)
    R = axis_angle_to_rotation(x[:, :3])
    # src -> c + R (src - c) + v
    return compose_pose(R, c[:, 0] + x[:, 3:] - torch.einsum("bij,bj->bi", R, c[:, 0]))


class CorrespondenceRefiner(IterativeRefiner):
    """Iterative refiner by dense model correspondences, on the points transformed by the current estimate.

    Each step moves the points into the estimated object frame, p_obj = T_est^-1 p, and finds
    each point's nearest model surface point q (of ``n_model_points`` sampled on the mesh,
    with normal n): the point-to-plane offset o = ((q - p_obj) . n) n, with n and |q - p_obj|,
    is the geometric evidence of where the point lies on the model. A shared MLP on each
    point's position, that evidence and its colour features, with the max+mean pooled
    features of the target points beside it, predicts a correction c and a weight: the
    point's model coordinates are m = p_obj + o + c. The rigid Delta with Delta m ~ p_obj
    (weighted Kabsch) gives T_new = T_est @ Delta. With c = 0 and equal weights a step is one
    point-to-plane ICP step on the target points (the start); training teaches the weights
    (background, occlusion edges) and the corrections (sliding along the surface, noise).
    With ``gate`` (object diameters), a step leaves out the target points farther than that
    from the model surface at the current estimate, as ICP bounds its correspondence distance
    (:meth:`within_gate`): points of a support surface, clutter or an occluder that the
    segmentation kept, where the learned weights did not learn to drop them.

    The model points are buffers (saved in the state_dict); :meth:`set_model` fills them.
    forward(points (B,N,3) m camera frame, colour (B,N,C), target (B,N) bool, T_est (B,4,4),
    obj_index (B,)) -> T_new (B, 4, 4); :meth:`step` also returns m (B, N, 3) (object frame, m)."""

    OFFSET_UNIT_M = 0.02  # offsets enter the MLP in units of 2 cm, clamped to +-5 units

    GATE_MEDIANS = 3.0  # the gate is at least this many times the crop's median target distance

    def __init__(self, colour_channels: int, dims: tuple[int, int], n_objects: int, n_model_points: int,
                 solver: Literal["point_to_plane", "point_to_point"] = "point_to_plane",
                 gate: float | None = None) -> None:
        super().__init__(colour_channels, dims, extra_channels=7)
        if gate is not None and gate <= 0:
            raise ValueError(f"gate must be positive (object diameters) or None, got {gate}")
        self.n_objects, self.solver, self.gate = n_objects, solver, gate
        self._diameters: tuple[tuple[int, int], Tensor] | None = None  # (buffer version, (n_objects,) m)
        self.register_buffer("model_xyz", torch.zeros(n_objects, n_model_points, 3))
        self.register_buffer("model_normals", torch.zeros(n_objects, n_model_points, 3))
        self.head_mlp = PointMLP(2 * dims[-1], [dims[0]])
        self.corr = nn.Linear(dims[0], 3 * n_objects)
        self.weight = nn.Linear(dims[0], n_objects)
        self._trees: dict[int, tuple[tuple[int, int], cKDTree]] = {}  # per object: (buffer version, k-d tree)
        with torch.no_grad():  # start as plain ICP steps: no correction, equal weights
            for lin in (self.corr, self.weight):
                lin.weight.zero_()
                lin.bias.zero_()

    @torch.no_grad()
    def set_model(self, index: int, points: Tensor, normals: Tensor) -> None:
        """Object ``index``'s surface: points (M, 3) m object frame and unit normals (M, 3)."""
        self.model_xyz[index] = torch.as_tensor(points, dtype=self.model_xyz.dtype)
        self.model_normals[index] = torch.as_tensor(normals, dtype=self.model_normals.dtype)

    @torch.no_grad()
    def nearest_model_point(self, p_obj: Tensor, obj_index: Tensor) -> Tensor:
        """Index (B, N) long of each point's nearest model point (p_obj (B, N, 3) m, object
        frame). Exact: on the CPU a k-d tree per object (SciPy; kept until the model buffer
        changes), 0.2 ms for 384 points where the brute-force distances to 6144 samples took
        6 ms, queried once per object for all its samples on torch's intra-op threads; on a GPU
        the brute-force distances, one sample at a time. A non-finite point is searched at the
        origin."""
        if p_obj.is_cuda:  # one sample at a time: N x M distances
            return torch.stack([torch.cdist(p[None], self.model_xyz[o][None])[0].argmin(dim=-1)
                                for p, o in zip(p_obj, obj_index, strict=True)])
        key = (self.model_xyz._version, self.model_xyz.data_ptr())
        P = np.nan_to_num(p_obj.detach().numpy().astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        out = np.empty(P.shape[:2], dtype=np.int64)
        objs = np.asarray(obj_index.tolist(), dtype=np.int64)
        for o in np.unique(objs).tolist():
            cached = self._trees.get(o)
            if cached is None or cached[0] != key:
                cached = (key, cKDTree(self.model_xyz[o].numpy().astype(np.float64)))
                self._trees[o] = cached
            rows = np.flatnonzero(objs == o)
            idx = cached[1].query(P[rows].reshape(-1, 3), workers=torch.get_num_threads())[1]
            out[rows] = idx.reshape(len(rows), P.shape[1])
        return torch.from_numpy(out)

    @torch.no_grad()
    def diameters_m(self) -> Tensor:
        """(n_objects,) each object's diameter in metres: the largest distance between two of
        its surface samples (0 for an object whose buffer is unset); kept until the model
        buffer changes."""
        key = (self.model_xyz._version, self.model_xyz.data_ptr())
        if self._diameters is None or self._diameters[0] != key:
            d = [mesh_diameter(m.numpy().astype(np.float64)) if bool(m.abs().sum() > 0) else 0.0
                 for m in self.model_xyz]
            self._diameters = (key, torch.tensor(d, dtype=self.model_xyz.dtype))
        return self._diameters[1]

    def within_gate(self, target: Tensor, distance: Tensor, obj_index: Tensor) -> Tensor:
        """(B, N) bool: the target points (B, N) bool whose distance (B, N) m to the model
        surface is under ``gate`` x their object's diameter (ICP's maximum correspondence
        distance), or under ``GATE_MEDIANS`` x the crop's median target distance where that is
        larger: an estimate far off keeps its points instead of a few chance ones, and every
        crop keeps at least the half of its target nearest to the model. Without a gate, the
        target."""
        if self.gate is None:
            return target
        tau = self.gate * self.diameters_m().to(distance)[obj_index][:, None]
        median = torch.nanmedian(torch.where(target, distance, torch.nan), dim=1, keepdim=True).values
        tau = torch.maximum(tau, self.GATE_MEDIANS * torch.nan_to_num(median, nan=0.0))
        return target & (distance < tau)

    def model_evidence(self, p_obj: Tensor, obj_index: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Point-to-plane offsets o (B, N, 3) m to the nearest model points, their unit normals
        (B, N, 3), the MLP's evidence features (B, N, 7): o and the distance in 2 cm units
        (clamped), the normal; and the distances (B, N) m to the nearest model points."""
        nearest = self.nearest_model_point(p_obj, obj_index)
        obj = obj_index[:, None].expand_as(nearest)  # index the buffers directly: no (B, M, 3) copy
        qn, nn_ = self.model_xyz[obj, nearest], self.model_normals[obj, nearest]
        d = qn - p_obj
        o = (d * nn_).sum(-1, keepdim=True) * nn_
        u = self.OFFSET_UNIT_M
        dist = d.norm(dim=-1)
        feats = torch.cat([(o / u).clamp(-5, 5), (dist[..., None] / u).clamp(max=5), nn_], dim=-1)
        return o, nn_, feats, dist

    def step(self, points: Tensor, colour: Tensor, target: Tensor, T_est: Tensor, obj_index: Tensor
             ) -> tuple[Tensor, Tensor]:
        p_obj = to_object_frame(points, T_est)
        o, normals, evidence, dist = self.model_evidence(p_obj, obj_index)
        scale, f, g = self.encode(p_obj, colour, target, evidence)
        h = self.head_mlp(torch.cat([f, g[:, None, :].expand_as(f)], dim=-1))
        c = _select(self.corr(h), obj_index, 3) * scale
        used = self.within_gate(target, dist, obj_index)
        w = torch.sigmoid(_select(self.weight(h), obj_index, 1)[..., 0]) * used
        model_xyz = p_obj + o + c
        if self.solver == "point_to_plane":
            delta = invert_pose(weighted_point_to_plane(p_obj, model_xyz, normals, w + 1e-6 * used))
        else:
            delta = weighted_kabsch(model_xyz, p_obj, w + 1e-6 * used)
        return T_est @ delta, model_xyz

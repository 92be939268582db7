"""The wrist view's object estimates, relative to the TCP: where the frozen backbone's wrist camera
places each task object, the perceived objects' input where the gripper is near its object.

    wr = WristReadout.from_head(head, kp_weight, kp_bias, wrist_slice=(42, 59), n_tokens=59, d=128)
    rel, seen = wr(tokens, state)   # tokens [B, N, d] (Backbone.encode), raw states [B, S] (TCP
                                    # position, then its 6D rotation) -> object - TCP [B, K, 3]
                                    # (m, world axes), P(object in the wrist view) [B, K]
    w = trust(rel, seen)            # [B, K]: how much the perceived input takes from `rel`

Why: the grounding head (`rsclviz.model.readout`) regresses world positions linearly from every
view's tokens. Where the gripper is at its object -- most of a demonstration's frames -- the
shoulder views see the object covered and the head misses by 3.0-3.5 cm RMSE (reach target, cube;
`analyses/results/wrist_readout_paper.md`), while the wrist camera sees it up close. A linear map
of tokens cannot turn an image position and a depth into a 3-d point (x = u * depth is a product),
so this readout does the geometry explicitly instead of hoping a linear head learns it:
- (u, v): the view's supervised keypoint k (`BackboneConfig.locate`: keypoint k is trained towards
  task object k in every view), recovered exactly from the keypoint token, which is a linear layer
  of the keypoints' coordinates (`kp_token`, full column rank: its pseudo-inverse undoes it);
- depth: a ridge read-out of log depth from the view's tokens, and P(in view): a logistic one, both
  fitted on the annotated frames of grounding pre-training (`rsclviz.train.wrist_head`);
- the pinhole model (MuJoCo's: the camera looks along -z, y up, square views), the camera's mount on
  the hand (fixed: saved with the fit), and the TCP's rotation from the proprioceptive state.
No robot state is used to fit it (the labels are the annotated frames' pixel positions and depths);
at run time it reads the frames' tokens and the state the decoder reads anyway.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from rsclviz.model.backbone import sinusoid

# The wrist estimate is trusted within TRUST_RADIUS of the TCP (a logistic step TRUST_SOFTNESS
# wide), where it sees the object: measured on the paper preset's frames (the results page above),
# it beats the head within 6-10 cm of the reach target, cube and place target and within 3-6 cm of
# the handle, and loses beyond (a far object is a few pixels, its depth a guess); 6 cm is the
# common radius (per-object radii of 3-15 cm move the fused RMSE by <= 0.1 cm except the place
# target's tail).
TRUST_RADIUS = 0.06
TRUST_SOFTNESS = 0.01
DEPTH_RANGE = (0.01, 2.0)   # m: the depth read-out is clamped to this range


def rotation_from_6d(v: torch.Tensor) -> torch.Tensor:
    """[B, 6] (the first two columns of R) -> rotations [B, 3, 3] (Gram-Schmidt; columns x, y, z)."""
    a, b = v[:, :3], v[:, 3:6]
    x = a / a.norm(dim=1, keepdim=True)
    b = b - x * (x * b).sum(1, keepdim=True)
    y = b / b.norm(dim=1, keepdim=True)
    return torch.stack([x, y, torch.linalg.cross(x, y)], dim=2)


def unproject(uv: torch.Tensor, depth: torch.Tensor, tan_half: torch.Tensor | float) -> torch.Tensor:
    """Image positions uv [..., 2] in [0, 1] (u right, v down) at `depth` [...] (m, along the
    optical axis) -> camera-frame points [..., 3] of a square pinhole camera whose field of view
    is 2 atan(tan_half) (MuJoCo's convention: it looks along -z, y up)."""
    x = (2 * uv[..., 0] - 1) * depth * tan_half
    y = (1 - 2 * uv[..., 1]) * depth * tan_half
    return torch.stack([x, y, -depth], dim=-1)


def trust(rel: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """Weight [B, K] of the wrist estimate: P(in view) times a logistic step that is 1/2 at
    TRUST_RADIUS of the estimated distance |rel| [B, K, 3]."""
    return seen * torch.sigmoid((TRUST_RADIUS - rel.norm(dim=-1)) / TRUST_SOFTNESS)


class WristReadout(nn.Module):
    def __init__(self, n_tokens: int, wrist_slice: tuple[int, int], d: int, n_objects: int):
        """Zero buffers of the right shapes (filled by `from_head` or a state dict): the backbone's
        `n_tokens` tokens of width `d`, the wrist view's at `wrist_slice` (its keypoint token
        last), `n_objects` located objects."""
        super().__init__()
        a, b = (int(x) for x in wrist_slice)
        self.n_tokens, self.wrist_slice, self.n_objects = int(n_tokens), (a, b), int(n_objects)
        n_in = (b - a) * d
        self.register_buffer("depth_weight", torch.zeros(n_objects, n_in))
        self.register_buffer("depth_bias", torch.zeros(n_objects))
        self.register_buffer("seen_weight", torch.zeros(n_objects, n_in))
        self.register_buffer("seen_bias", torch.zeros(n_objects))
        self.register_buffer("kp_inverse", torch.zeros(2 * n_objects, d))   # keypoint token -> (x, y) in [-1, 1]
        self.register_buffer("kp_bias", torch.zeros(d))
        self.register_buffer("cam_rot", torch.eye(3))        # camera axes in the hand frame (columns)
        self.register_buffer("cam_offset", torch.zeros(3))   # camera position - TCP, hand frame (m)
        self.register_buffer("tan_half", torch.ones(()))
        self.register_buffer("code", sinusoid(n_tokens, d)[a:b].clone(), persistent=False)

    @classmethod
    def from_head(cls, head: dict[str, torch.Tensor], kp_weight: torch.Tensor, kp_bias: torch.Tensor,
                  wrist_slice: tuple[int, int], n_tokens: int, d: int) -> "WristReadout":
        """From a fitted wrist head (`rsclviz.train.wrist_head.load_wrist_head`) and the backbone's
        keypoint-token layer (`encoder.kp_token`: weight [d, 2K], bias [d]); only the first
        n_objects keypoints (the located ones) are read."""
        k = int(head["depth_bias"].numel())
        wr = cls(n_tokens, wrist_slice, d, k)
        if tuple(head["depth_weight"].shape) != tuple(wr.depth_weight.shape):
            raise ValueError(f"wrist head of shape {tuple(head['depth_weight'].shape)}, expected "
                             f"{tuple(wr.depth_weight.shape)} for {wrist_slice[1] - wrist_slice[0]} tokens of width {d}")
        if kp_weight.shape[0] != d or kp_weight.shape[1] < 2 * k:
            raise ValueError(f"keypoint token layer of shape {tuple(kp_weight.shape)} cannot hold {k} keypoints of width {d}")
        inverse = torch.linalg.pinv(kp_weight.double()).float()   # [2K_all, d]
        with torch.no_grad():
            for name in ("depth_weight", "depth_bias", "seen_weight", "seen_bias", "cam_rot", "cam_offset"):
                getattr(wr, name).copy_(head[name])
            wr.tan_half.fill_(float(head["tan_half"].reshape(-1)[0]))
            wr.kp_inverse.copy_(inverse[: 2 * k])
            wr.kp_bias.copy_(kp_bias)
        return wr

    def keypoints(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, N, d] -> the wrist view's located keypoints [B, K, 2] as (u, v) in [0, 1]."""
        kp_tok = tokens[:, self.wrist_slice[1] - 1] - self.code[-1]
        xy = (kp_tok - self.kp_bias) @ self.kp_inverse.T
        return (xy.reshape(len(tokens), self.n_objects, 2) + 1) / 2

    def camera_points(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens [B, N, d] -> (camera-frame positions [B, K, 3] (m), P(in view) [B, K])."""
        a, b = self.wrist_slice
        f = (tokens[:, a:b] - self.code).flatten(1)
        lo, hi = (math.log(x) for x in DEPTH_RANGE)
        depth = (f @ self.depth_weight.T + self.depth_bias).clamp(lo, hi).exp()
        seen = torch.sigmoid(f @ self.seen_weight.T + self.seen_bias)
        return unproject(self.keypoints(tokens), depth, self.tan_half), seen

    def forward(self, tokens: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens [B, N, d], raw states [B, S] (TCP position [0:3], 6D rotation [3:9]) ->
        (object - TCP [B, K, 3] in world axes (m), P(in view) [B, K])."""
        p_cam, seen = self.camera_points(tokens)
        hand = p_cam @ self.cam_rot.T + self.cam_offset                 # [B, K, 3], hand frame
        rot = rotation_from_6d(state[:, 3:9])                          # [B, 3, 3]
        return hand @ rot.transpose(1, 2), seen

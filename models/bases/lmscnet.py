"""LMSCNet and LMSCNet-SS (Roldão et al., 3DV 2020), the exact architecture, in our axis order.

The original treats the height axis z as the channels of a 2D U-Net over the (x, y) plane: its
loader reshapes each grid to ``(x, z, y)`` and the network permutes ``[B, 1, x, z, y]`` to
``[B, z, x, y]``. Its 3D segmentation heads add a channel axis and convolve ``[B, 1, z, x, y]``;
their outputs ``[B, 20, z, x, y]`` are permuted to ``(x, z, y)`` by the original. This module
takes ``[B, 1, X, Y, Z]`` and returns ``[B, 20, X, Y, Z]``; inside, every tensor is laid out as the
original lays it out (``[B, z, x, y]`` for 2D, ``[B, C, z, x, y]`` for 3D), so the official
weights (``reference/lmscnet_state_dict.txt``) mean what they meant upstream: Conv3d kernels are
indexed ``[out, in, kz, kx, ky]``, Conv2d kernels ``[out, in, kx, ky]``.

Widths follow the depth: with ``f = Z`` (32 on SemanticKITTI) the encoder has f, 1.5f, 2f, 2.5f
channels (32/48/64/80) and the decoder's per-scale 2D outputs carry f/8, f/4, f/2, f channels —
the z extent of the 1:8, 1:4, 1:2 and 1:1 scales. X, Y and Z must be divisible by 8.
"""

from __future__ import annotations

import logging
import os

import torch
import torch.nn.functional as F
from torch import nn

from models.bases.interface import SSCBase, check_occupancy, strict_load, torch_load_state_dict
from models.semkitti import GRID_SHAPE, NUM_CLASSES

log = logging.getLogger(__name__)

SCALES = ("1_1", "1_2", "1_4", "1_8")
OFFICIAL_PARAMETERS = {"lmscnet": 393_128, "lmscnet-ss": 348_044}


class SegmentationHead(nn.Module):
    """The 3D head: Conv3d 1->8, three dilated residual branches (d = 1, 2, 3), Conv3d 8->classes.

    ``[B, Z', X', Y']`` (2D features whose channels are the z extent) -> ``[B, classes, Z', X', Y']``.
    """

    def __init__(
        self,
        in_planes: int = 1,
        planes: int = 8,
        num_classes: int = NUM_CLASSES,
        dilations: tuple[int, ...] = (1, 2, 3),
    ):
        super().__init__()
        self.conv0 = nn.Conv3d(in_planes, planes, kernel_size=3, padding=1)
        self.conv1 = nn.ModuleList(
            nn.Conv3d(planes, planes, kernel_size=3, padding=d, dilation=d, bias=False) for d in dilations
        )
        self.bn1 = nn.ModuleList(nn.BatchNorm3d(planes) for _ in dilations)
        self.conv2 = nn.ModuleList(
            nn.Conv3d(planes, planes, kernel_size=3, padding=d, dilation=d, bias=False) for d in dilations
        )
        self.bn2 = nn.ModuleList(nn.BatchNorm3d(planes) for _ in dilations)
        self.conv_classes = nn.Conv3d(planes, num_classes, kernel_size=3, padding=1)
        # channels-last 3D activations: oneDNN's 8-channel 3D convs (and above all their backward)
        # run 2-4x faster that way on this CPU; off by default so inference keeps the reference layout
        self.channels_last = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x[:, None]
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last_3d)
        x = F.relu(self.conv0(x))
        y = None
        for conv1, bn1, conv2, bn2 in zip(self.conv1, self.bn1, self.conv2, self.bn2):
            branch = bn2(conv2(F.relu(bn1(conv1(x)))))
            y = branch if y is None else y + branch
        x = F.relu(y + x)
        return self.conv_classes(x)


def _encoder_block(c_in: int, c_out: int, pool: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.MaxPool2d(2)] if pool else []
    layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(), nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU()]
    return nn.Sequential(*layers)


class LMSCNet(SSCBase):
    """LMSCNet (``single_scale=False``, 393,128 parameters) or LMSCNet-SS (348,044) at the official grid.

    ``forward(occupancy [B,1,X,Y,Z] float32, scans=None) -> [B, num_classes, X, Y, Z]`` float32 logits;
    ``forward_multiscale(occupancy) -> {"1_1": [B,C,X,Y,Z], "1_2": [B,C,X/2,Y/2,Z/2], "1_4": ...,
    "1_8": ...}`` (only ``"1_1"`` for the single-scale variant). ``grid`` fixes Z (the 2D channel
    count); X and Y may differ at run time as long as they are divisible by 8.
    """

    needs_scan = False

    def __init__(
        self, num_classes: int = NUM_CLASSES, grid: tuple[int, int, int] = GRID_SHAPE, single_scale: bool = False
    ):
        super().__init__()
        grid = tuple(int(g) for g in grid)
        if len(grid) != 3 or any(g <= 0 or g % 8 for g in grid):
            raise ValueError(f"LMSCNet grid must be three positive sizes divisible by 8, got {grid}")
        self.config = {"num_classes": int(num_classes), "grid": list(grid), "single_scale": bool(single_scale)}
        self.num_classes = int(num_classes)
        self.grid = grid
        self.single_scale = bool(single_scale)
        f = grid[2]
        f15, f2, f25, f8, f4, f2_ = int(f * 1.5), int(f * 2), int(f * 2.5), f // 8, f // 4, f // 2
        self.Encoder_block1 = _encoder_block(f, f, pool=False)
        self.Encoder_block2 = _encoder_block(f, f15, pool=True)
        self.Encoder_block3 = _encoder_block(f15, f2, pool=True)
        self.Encoder_block4 = _encoder_block(f2, f25, pool=True)
        # 1:8
        self.conv_out_scale_1_8 = nn.Conv2d(f25, f8, 3, padding=1)
        self.deconv_1_8__1_2 = nn.ConvTranspose2d(f8, f8, kernel_size=4, stride=4)
        self.deconv_1_8__1_1 = nn.ConvTranspose2d(f8, f8, kernel_size=8, stride=8)
        # 1:4
        self.deconv1_8 = nn.ConvTranspose2d(f8, f8, kernel_size=6, stride=2, padding=2)
        self.conv1_4 = nn.Conv2d(f2 + f8, f2, 3, padding=1)
        self.conv_out_scale_1_4 = nn.Conv2d(f2, f4, 3, padding=1)
        self.deconv_1_4__1_1 = nn.ConvTranspose2d(f4, f4, kernel_size=4, stride=4)
        # 1:2
        self.deconv1_4 = nn.ConvTranspose2d(f4, f4, kernel_size=6, stride=2, padding=2)
        self.conv1_2 = nn.Conv2d(f15 + f4 + f8, f15, 3, padding=1)
        self.conv_out_scale_1_2 = nn.Conv2d(f15, f2_, 3, padding=1)
        # 1:1
        self.deconv1_2 = nn.ConvTranspose2d(f2_, f2_, kernel_size=6, stride=2, padding=2)
        self.conv1_1 = nn.Conv2d(f8 + f4 + f2_ + f, f, 3, padding=1)
        self.seg_head_1_1 = SegmentationHead(1, 8, self.num_classes)
        if not self.single_scale:
            self.seg_head_1_2 = SegmentationHead(1, 8, self.num_classes)
            self.seg_head_1_4 = SegmentationHead(1, 8, self.num_classes)
            self.seg_head_1_8 = SegmentationHead(1, 8, self.num_classes)

    def use_channels_last(self, enabled: bool = True) -> "LMSCNet":
        """Run the 3D heads on channels-last activations (faster training on CPU; the same function
        up to float rounding). Returns self."""
        for m in self.modules():
            if isinstance(m, SegmentationHead):
                m.channels_last = bool(enabled)
        return self

    @staticmethod
    def _to_original(occupancy: torch.Tensor) -> torch.Tensor:
        """``[B, 1, X, Y, Z]`` -> the original's 2D input ``[B, Z, X, Y]``."""
        return occupancy[:, 0].permute(0, 3, 1, 2)

    @staticmethod
    def _to_ours(scores: torch.Tensor) -> torch.Tensor:
        """A head output ``[B, C, Z, X, Y]`` -> ``[B, C, X, Y, Z]``."""
        return scores.permute(0, 1, 3, 4, 2)

    def _check(self, occupancy: torch.Tensor) -> None:
        check_occupancy(occupancy, divisible_by=(8, 8, 8), depth=self.grid[2], who="LMSCNet")

    def _decode(self, occupancy: torch.Tensor, all_scales: bool) -> dict[str, torch.Tensor]:
        x = self._to_original(occupancy)
        skip_1_1 = self.Encoder_block1(x)
        skip_1_2 = self.Encoder_block2(skip_1_1)
        skip_1_4 = self.Encoder_block3(skip_1_2)
        skip_1_8 = self.Encoder_block4(skip_1_4)

        out_1_8 = self.conv_out_scale_1_8(skip_1_8)
        out = F.relu(self.conv1_4(torch.cat((self.deconv1_8(out_1_8), skip_1_4), 1)))
        out_1_4 = self.conv_out_scale_1_4(out)
        out = torch.cat((self.deconv1_4(out_1_4), skip_1_2, self.deconv_1_8__1_2(out_1_8)), 1)
        out_1_2 = self.conv_out_scale_1_2(F.relu(self.conv1_2(out)))
        out = torch.cat(
            (self.deconv1_2(out_1_2), skip_1_1, self.deconv_1_4__1_1(out_1_4), self.deconv_1_8__1_1(out_1_8)), 1
        )
        out_1_1 = F.relu(self.conv1_1(out))

        scores = {"1_1": self._to_ours(self.seg_head_1_1(out_1_1))}
        if all_scales:
            scores["1_2"] = self._to_ours(self.seg_head_1_2(out_1_2))
            scores["1_4"] = self._to_ours(self.seg_head_1_4(out_1_4))
            scores["1_8"] = self._to_ours(self.seg_head_1_8(out_1_8))
        return scores

    def forward(self, occupancy: torch.Tensor, scans=None) -> torch.Tensor:
        """``[B,1,X,Y,Z]`` float32 -> ``[B, num_classes, X, Y, Z]`` float32 logits (full scale)."""
        self._check(occupancy)
        return self._decode(occupancy, all_scales=False)["1_1"]

    def forward_multiscale(self, occupancy: torch.Tensor) -> dict[str, torch.Tensor]:
        """All scales for training: ``"1_k"`` -> ``[B, C, X/k, Y/k, Z/k]`` float32 logits.

        LMSCNet-SS returns only ``"1_1"`` (it has no lower-scale heads).
        """
        self._check(occupancy)
        return self._decode(occupancy, all_scales=not self.single_scale)


def build_lmscnet(config: dict) -> LMSCNet:
    """Architecture builder: ``{}`` is the official LMSCNet (grid 256x256x32, 20 classes)."""
    config = dict(config)
    config.setdefault("single_scale", False)
    return LMSCNet(**config)


def build_lmscnet_ss(config: dict) -> LMSCNet:
    """Architecture builder: ``{}`` is the official LMSCNet-SS (single scale)."""
    config = dict(config)
    if config.get("single_scale", True) is not True:
        raise ValueError("lmscnet-ss is the single-scale variant; use 'lmscnet' for single_scale=False")
    config["single_scale"] = True
    return LMSCNet(**config)


def load_official_lmscnet(
    path: str | os.PathLike, config: dict | None = None, *, single_scale: bool | None = None
) -> LMSCNet:
    """Load an official LMSCNet / LMSCNet-SS checkpoint (a torch file; weights under ``"model"``).

    Read with ``weights_only=True``; loaded strictly (every key consumed, every shape equal).
    ``single_scale=None`` detects the variant from the presence of ``seg_head_1_2`` keys.
    """
    state = torch_load_state_dict(path, entry="model", who="LMSCNet")
    if single_scale is None:
        single_scale = not any(k.startswith("seg_head_1_2.") for k in state)
    model = LMSCNet(**{**(config or {}), "single_scale": single_scale})
    strict_load(model, state, who="LMSCNet-SS" if single_scale else "LMSCNet")
    log.info(
        "loaded official %s checkpoint %s (%d tensors)", "LMSCNet-SS" if single_scale else "LMSCNet", path, len(state)
    )
    return model.eval()

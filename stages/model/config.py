"""The network's and the losses' settings as plain validated dataclasses, without torch: the configs a stage's
params, a plan's keys and a model file's header need, importable by anything that must not pay for torch at start-up
(``import stages.app``). ``stages/model/network.py`` and ``stages/model/losses.py`` build on them.
"""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from pipeline.validation import Float, Int, Invalid, config_dataclass

# The band frame rule's default half-width, in deviations of the narrow fit's residual, for a narrow fit of the
# K = 128 nearest: chosen on synth-val over 2-8 by the frame's own normal error (reports/synth-val/README.md).
BAND_WIDTH = 4.0

# Per-point widths 3 -> 64 -> 128 -> 1024, then FC 1024 -> 512 -> 256 -> 4 (PCPNet QSTN, docs/method.md §3.2).
PAPER_WIDTHS = (64, 128, 1024, 512, 256)

# EncodeNet's densely connected GraphConv: 3 layers of growth_rate channels on top of conv_channels.
DENSE_LAYERS = 3


@config_dataclass
class NetworkConfig:
    """Widths and point counts of ``Network``; defaults are the paper's (docs/method.md §3.1, §3.2, §4).

    patch_points: K, points per local patch, >= 16 (so that M >= 1). global_points: R, points per global sample,
    >= 8. encode_knn: graph neighbours per patch point in the local EncodeNet, in [1, K); 1 makes it per-point.
    conv_channels, growth_rate: EncodeNet block width and dense growth (code = conv + 3 growth channels).
    position_width, fusion_width, fusion_out: FusionNet position embedding, hidden and output widths;
    fusion_width > position_width + code. encoder_width: PointEncoder output width (its PileConvs run at twice
    it). decoder_width, attention_width: fusion/decoder width and the attention query/value width.
    qstn_widths: ``QSTN`` widths, 5 ints >= 1. global_branch: False drops the global encoder (Table 4 "single
    branch"). qstn: False replaces the QSTN by the identity (Table 4 without "+ QSTN"). patch_reach: the local
    patch's K points span the query's patch_reach x K nearest (``stages.ops.patches.patch_ranks``; 1: the K nearest,
    the paper's patch; docs/method.md §2.3). patch_frame: with patch_reach > 1, whose radius and PCA frame normalise
    the patch: ``spread``, the K points it takes, or ``nearest``, the K nearest (its far points then lie beyond
    radius 1). frame_points: the patch's PCA frame is that of the frame_points nearest (None: of the points the
    radius is taken from), a wider plane fit to start from where noise needs it. frame_rule: with frame_points,
    ``wide``: every patch's frame is that of the frame_points nearest; ``residual``: only where its plane fit's
    residual looks like noise, else that of the points the radius is taken from (``stages.ops.pca.residual_frames``);
    ``band``: that of those of the frame_points nearest within a band about the K nearest's plane
    (``stages.ops.pca.band_frames``; needs patch_reach 1); both need frame_points > patch_points. band_points,
    band_width: with ``band``, the narrow plane is that of the band_points nearest (None: the K nearest) and the
    band's half-width band_width deviations of its residual. fine_points: a second, finer scale beside the patch: its
    first fine_points rows (with patch_reach 1, the query's fine_points nearest), rescaled to their own unit ball and
    max-pooled by an encoder of their own into a code the fusion joins to each patch point (None: no fine scale, the
    paper's network; docs/method.md §3.1); needs encode_knn < fine_points < patch_points. frame_prior: the heads
    regress a correction of the frame's normal instead of the normal itself (docs/method.md §3.1): n = normalise(e3 @ R
    + h), the heads' last layers starting at zero, so that an untrained network returns its frame's normal (False:
    the paper's heads).
    Every width and count is an int >= 1 unless a larger minimum is given; a bad value raises ValueError
    (``pipeline.validation`` wording).
    """

    patch_points: Int = Field(700, ge=16)
    global_points: Int = Field(1200, ge=8)
    encode_knn: Int = Field(16, ge=1)
    conv_channels: Int = Field(24, ge=1)
    growth_rate: Int = Field(12, ge=1)
    position_width: Int = Field(64, ge=1)
    fusion_width: Int = Field(128, ge=1)
    fusion_out: Int = Field(64, ge=1)
    # the PileConvs' summaries halve these widths, so 1 would leave zero channels
    encoder_width: Int = Field(128, ge=2)
    decoder_width: Int = Field(128, ge=2)
    attention_width: Int = Field(64, ge=1)
    qstn_widths: tuple[Annotated[Int, Field(ge=1)], ...] = Field(PAPER_WIDTHS, min_length=5, max_length=5)
    global_branch: bool = True
    qstn: bool = True
    patch_reach: Int = Field(1, ge=1, le=64)
    patch_frame: Literal["spread", "nearest"] = "spread"
    frame_points: Int | None = Field(None, ge=3)
    frame_rule: Literal["wide", "residual", "band"] = "wide"
    band_points: Int | None = Field(None, ge=3)
    band_width: Float = Field(BAND_WIDTH, gt=0, allow_inf_nan=False)
    fine_points: Int | None = Field(None, ge=16)
    frame_prior: bool = False

    @model_validator(mode="after")
    def _check_sizes(self) -> NetworkConfig:
        if self.encode_knn >= self.patch_points:
            raise Invalid("encode_knn", f"< patch_points = {self.patch_points}", self.encode_knn)
        if self.fusion_width <= self.position_width + self.code_channels:
            bound = self.position_width + self.code_channels
            raise Invalid("fusion_width", f"> position_width + code channels = {bound}", self.fusion_width)
        if self.frame_rule != "wide" and (self.frame_points or 0) <= self.patch_points:
            raise Invalid("frame_rule", f"'wide' unless frame_points > patch_points = {self.patch_points}",
                          self.frame_rule)
        if self.band_points is not None and not (self.frame_rule == "band"
                                                 and self.band_points < (self.frame_points or 0)):
            raise Invalid("band_points", f"None unless frame_rule = 'band' and band_points < frame_points = "
                          f"{self.frame_points}", self.band_points)
        if self.band_width != BAND_WIDTH and self.frame_rule != "band":
            raise Invalid("band_width", f"{BAND_WIDTH} unless frame_rule = 'band'", self.band_width)
        if self.frame_rule == "band" and self.patch_reach != 1:
            raise Invalid("frame_rule", f"'wide' or 'residual' with patch_reach = {self.patch_reach} (the band's "
                          "plane is the K nearest's)", self.frame_rule)
        if self.fine_points is not None and not self.encode_knn < self.fine_points < self.patch_points:
            raise Invalid("fine_points", f"> encode_knn = {self.encode_knn} and < patch_points = "
                          f"{self.patch_points}", self.fine_points)
        if self.fine_points is not None and self.patch_reach != 1:
            raise Invalid("fine_points", "None unless patch_reach = 1 (the fine scale is the patch's nearest rows)",
                          self.fine_points)
        return self

    @classmethod
    def tiny(cls, **changes) -> NetworkConfig:
        """A 65k-parameter network on 64-point patches and global samples (M = 4), for tests; ``changes``
        override fields (an ablation flag, say)."""
        small = {"patch_points": 64, "global_points": 64, "encode_knn": 4, "conv_channels": 8, "growth_rate": 4,
                 "position_width": 8, "fusion_width": 32, "fusion_out": 8, "encoder_width": 16,
                 "decoder_width": 16, "attention_width": 8, "qstn_widths": (8, 16, 32, 16, 8)}
        return cls(**{**small, **changes})

    @property
    def code_channels(self) -> int:
        """Channels of the EncodeNet code: conv_channels + 3 growth_rate (60 by default)."""
        return self.conv_channels + DENSE_LAYERS * self.growth_rate

    @property
    def neighbours(self) -> int:
        """M, the patch rows 0..M-1 that get a weight and a normal: (K // 4) // 4 (43 by default)."""
        return self.patch_points // 4 // 4


# The losses' terms L1-L5 (stages/model/losses.py), in the order they are summed and logged.
TERMS = ("transform", "z", "center", "weight", "consistency")


@config_dataclass
class LossConfig:
    """Lambdas and variants of the losses (docs/method.md §3.3, §9.3, §9.4); defaults are the seed's final model.

    lambda_transform, lambda_z, lambda_center, lambda_weight, lambda_consistency: finite floats >= 0, default
    0.1, 0.5, 0.1, 1, 0.25 (lambda_z = 0 is Table 4 without "+ z-loss"). transform_form: "elementwise", ZTEE /
    DeepFit's mean over the 9 entries of (R * R.T - I)^2 (§9.3), or "matrix", the seed's |I - R R.T|_F^2, which
    is ~0 for any rotation. consistency: "sin", D = |n_pred x n_gt| (the final "+ neighbor-sin" model), or
    "mse", D = |n_pred - n_gt|^2 (the SHS default, which SHS weights by 0.5, the Table 4 baseline).
    A bad value raises ValueError (``pipeline.validation`` wording).
    """

    lambda_transform: Float = Field(0.1, ge=0, allow_inf_nan=False)
    lambda_z: Float = Field(0.5, ge=0, allow_inf_nan=False)
    lambda_center: Float = Field(0.1, ge=0, allow_inf_nan=False)
    lambda_weight: Float = Field(1.0, ge=0, allow_inf_nan=False)
    lambda_consistency: Float = Field(0.25, ge=0, allow_inf_nan=False)
    transform_form: Literal["elementwise", "matrix"] = "elementwise"
    consistency: Literal["sin", "mse"] = "sin"

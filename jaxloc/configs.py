"""Frozen configuration dataclasses and the named training presets ("cpu", "paper").

A preset is a complete :class:`TrainConfig`; the CLI picks one with ``--preset`` and every other
knob stays in code (``dataclasses.replace`` to experiment). Units are metres and pixels.
"""

from __future__ import annotations

import dataclasses

from jaxloc.errors import JaxlocError


@dataclasses.dataclass(frozen=True)
class PointCloudConfig:
    """How the neural point cloud is built from the reference RGB-D frames (Sec. 3.1)."""

    voxel_size: float = 0.02
    """Edge (m) of the voxels the dense back-projected depth points are downsampled to."""
    max_dense_points: int = 320_000
    """Upper bound on dense points: the voxel grows by 1.25x until the cloud fits."""
    pixel_stride: int = 2
    """Back-project every n-th pixel of each depth map (before voxel downsampling)."""
    keypoints_per_frame: int = 500
    """Detected keypoints per reference frame back-projected as extra points (0 = none)."""
    max_depth: float = 20.0
    """Depth (m) above which depth pixels are treated as invalid."""
    depth_edge_rel: float = 0.05
    """Depth pixels within ``depth_edge_px`` of a depth discontinuity (a neighbour's depth
    differs by more than this fraction, or a neighbour has no depth) are not back-projected:
    a depth sensor's flying pixels between two surfaces and its edges misregistered to
    colour (:func:`jaxloc.pointcloud.depth_edges`). 0 = keep every valid pixel."""
    depth_edge_px: int = 1
    """Half-width (pixels) of the window that test looks at."""
    patch_half: int = 3
    """> 0: each dense point keeps a (2h+1)^2 pixel patch of its source image (uint8) that the
    field's base colour reads where the ray meets the point's tangent plane (a point-local
    affine texture map, :func:`jaxloc.field.point_colours`); 0 = each point's constant
    colour ``rgb``."""
    cover_rel_tol: float = 0.0
    """> 0: the frames are back-projected in order and a frame keeps only the depth pixels that
    no earlier frame's points cover within this fraction of the depth
    (:func:`jaxloc.pointcloud.uncovered`): on a real recording, whose reference poses disagree
    by centimetres, each surface then comes from one frame instead of several offset layers
    (rendered as ghosts and blur). 0 (default) = every frame's pixels."""
    patch_span_voxels: float = 1.0
    """A patch spans at least this many voxels of surface (fronto-parallel): where one pixel a
    texel would span less (a near point: on real RGB-D a 2 cm voxel is 10-20 pixels at
    0.5-1 m), its texels are spread wider (:func:`jaxloc.pointcloud.extract_patches`), so
    that the points' patches tile the surface. 0 = one pixel a texel."""


@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """Sizes of the point radiance field and the feature adaptation module (static)."""

    k: int = 4
    """Neighbours per sample (the paper's K)."""
    radius_voxels: float = 2.0
    """Neighbour search radius in voxel sizes."""
    n_samples: int = 8
    """Samples per ray, taken only inside occupied space."""
    candidate_step_voxels: float = 1.0
    """Spacing (in voxel sizes) of the candidate depths along a ray from which the occupied
    samples are chosen (the code: 400 candidates between near and far). One voxel leaves
    samples for a second surface behind a foreground edge (at half a voxel the samples were
    all spent in the band around the first surface, so edges were fattened); depth and colour
    come from where the ray meets the points' planes, so they do not need denser samples."""
    feature_dim: int = 16
    """Scene-specific neural feature size produced by the adaptation module."""
    width: int = 64
    """Width of the field MLPs."""
    point_layers: int = 2
    """Layers of the per-neighbour MLP (feature, relative position) -> hidden."""
    adapt_width: int = 64
    """Width of the 4-layer adaptation MLP (Sec. 3.2)."""
    pos_freqs: int = 4
    """Frequencies of the relative-position encoding."""
    dir_freqs: int = 4
    """Frequencies of the view-direction encoding (the code uses 4)."""
    kind: str = "patch"
    """Which colour model the field has (:data:`FIELD_KINDS`): ``"patch"``, the colour head
    predicts a residual (logit space) on the blended colours the points copy from their source
    image (their patches, or their constant colours without patches); ``"pointnerf"``, the
    paper's field: each point's learned colour joins its neural feature as an input of the
    per-neighbour MLP and the colour head decodes the colour itself, so it is learned from
    every view that sees the point (no patches, no residual)."""
    near: float = 0.05
    """Near plane (m) along rays."""
    far: float = 12.0
    """Far plane (m) along rays; capped at the scene's deepest reference depth + radius."""


FIELD_KINDS = ("patch", "pointnerf")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: point cloud, field sizes and the optimiser schedule."""

    name: str = "cpu"
    """Preset name (recorded in train.json)."""
    points: PointCloudConfig = PointCloudConfig()
    field: FieldConfig = FieldConfig()
    steps: int = 1000
    """Optimiser steps; with the cosine decay the cpu preset's held-out PSNR on the default
    scene has levelled off by this count."""
    rays_per_step: int = 1024
    """Random rays per step, drawn uniformly over all training pixels."""
    lr_mlp: float = 5e-3
    """Adam learning rate of the MLPs (field and adaptation)."""
    lr_points: float = 2e-2
    """Adam learning rate of the per-point attributes (colour, confidence)."""
    lr_decay: float = 0.1
    """Final learning rate as a fraction of the initial one (cosine)."""
    depth_weight: float = 0.1
    """Weight of the L1 depth term (0 = photometric loss of Eq. 6 only)."""
    score_weight: float = 0.1
    """Weight of the score BCE (cross-view matchability labels)."""
    score_batch: int = 512
    """Labelled points per step for the score loss."""
    appearance: bool = False
    """Learn an affine colour (exposure and white balance: gain and bias per channel) per
    reference image with the field (:mod:`jaxloc.appearance`): a patch texel is mapped to the
    canonical colour by its source image's inverse, the rendered colour to the ray's image by
    that image's affine. The map then renders canonical colour."""
    appearance_weight: float = 1e-5
    """Weight of the mean squared per-image parameter (log gain, bias) in the loss."""
    label_points: int = 20_000
    """Points whose matchability labels are computed (subset of the cloud)."""
    label_views: int = 3
    """Other reference views each labelled point is tested in."""
    label_px: float = 4.0
    """A match is correct when the matched keypoint lies within this many pixels."""
    score_label: str = "matchability"
    """What the score learns: ``"matchability"``, the cross-view nearest-keypoint test
    (:func:`jaxloc.adapt.matchability_labels`) on random cloud points; ``"distinctive"``,
    on the keypoint points (the ones matched): re-detected in another reference and passing
    the ratio test against the rest of the map (:func:`jaxloc.adapt.distinctiveness_labels`)."""
    refine_ref_poses: bool = False
    """Before back-projecting, align the reference poses to each other by direct RGB-D
    alignment of neighbouring references and a pose graph anchored to the recorded poses
    (:mod:`jaxloc.ref_poses`): for recordings whose poses are off by millimetres and fractions
    of a degree (motion capture with clock offset or calibration error). Also reports
    ``psnr_holdout_aligned``, held-out frames rendered at their poses aligned the same way."""
    holdout_every: int = 20
    """Every n-th reference frame is held out: not used for rays nor for points."""
    holdout_pixels: int = 20_000
    """Random pixels per held-out frame rendered for ``psnr_holdout``."""
    checkpoint_every: int = 250
    """Steps between (atomic) checkpoints."""
    checkpoint_seconds: float = 60.0
    """Also checkpoint once this many seconds have passed since the last checkpoint, so a
    killed run loses at most that much work however few steps it has."""
    max_bad_steps: int = 25
    """Abort after this many consecutive non-finite steps."""
    seed: int = 0
    """Seed of ray sampling and initialisation."""

    def __post_init__(self):
        kind = self.field.kind
        if kind not in FIELD_KINDS:
            raise JaxlocError(f"configs: unknown field kind {kind!r}; choose one of "
                              f"{list(FIELD_KINDS)}")
        if kind == "pointnerf" and self.points.patch_half > 0:
            raise JaxlocError("configs: the pointnerf field reads no patches; build its cloud "
                              "with points.patch_half = 0 (with_field does)")


def cpu_preset() -> TrainConfig:
    """The default, sized for a 2-core CPU: the whole run on the default synthetic scene takes
    minutes there.

    Most of its held-out quality comes from reading each point's source patch where the ray
    meets the point's tangent plane, with own-surface masks so edges are not fattened; the
    first-order point colours alone score far lower. What error is left sits mostly at object
    edges, in a small fraction of the pixels. Figures: the README and benchmarks/.
    """
    return TrainConfig()


def paper_preset() -> TrainConfig:
    """The paper / released code's sizes (K = 8, 24 samples, 256-wide MLPs, 3136 rays)."""
    return TrainConfig(
        name="paper",
        points=PointCloudConfig(voxel_size=0.01, max_dense_points=1_000_000, pixel_stride=1,
                                keypoints_per_frame=800),
        field=FieldConfig(k=8, radius_voxels=4.0, n_samples=24, candidate_step_voxels=1.0,
                          feature_dim=32, width=256, point_layers=4, adapt_width=256),
        steps=30_000, rays_per_step=3136, lr_mlp=5e-4, lr_points=2e-3,
        label_points=100_000, checkpoint_every=1000)


PRESETS = {"cpu": cpu_preset, "paper": paper_preset}


SCORE_LABELS = ("matchability", "distinctive")


def with_field(config: TrainConfig, kind: str) -> TrainConfig:
    """``config`` with the field ``kind`` (``--field``).

    ``"pointnerf"`` drops the patches (the same points, without source texels) and keeps the
    preset's sizes and rates; ``"patch"`` gives the points their default patches.
    """
    if kind not in FIELD_KINDS:
        raise JaxlocError(f"configs: unknown field kind {kind!r}; choose one of "
                          f"{list(FIELD_KINDS)}")
    if kind == config.field.kind:
        return config
    if kind == "patch":
        return dataclasses.replace(
            config, points=dataclasses.replace(config.points,
                                               patch_half=PointCloudConfig.patch_half),
            field=dataclasses.replace(config.field, kind="patch"))
    return dataclasses.replace(config, points=dataclasses.replace(config.points, patch_half=0),
                               field=dataclasses.replace(config.field, kind="pointnerf"))


def get_preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise JaxlocError(f"configs: unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()

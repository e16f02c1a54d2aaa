"""P-CSG: penalty-based imitation learning with contrastive cross semantics generation (the paper).

Architecture (paper §3.3-3.4, official code as in models.md §1.3):

* a camera encoder and a LiDAR-BEV encoder, each pooled to an embedding (paper: ResNet-50 and
  ResNet-18 to 512; ``cpu`` preset: ResNet-lite to 128);
* per modality, MLP extractors of **shared** and **unique** features; Gaussian heads (mean,
  log-variance) on the shared features of both modalities;
* **cross semantics generation**: the LiDAR latent decodes the *camera's* semantic segmentation,
  the camera latent decodes the *BEV* segmentation (4 classes each), and a contrastive
  symmetric-KL loss with a 0.01 margin aligns the two shared Gaussians across the batch;
* the two shared Gaussians merged (mean of means, variance / 4 + variance / 4), a sample of the
  merge joins [camera, LiDAR, measurements (speed, previous steer/throttle/brake)] into an MLP to a
  64-d state, and TransFuser's GRU decoder (input ``x + target``) rolls out 4 waypoints;
* traffic-light (none/red/yellow/green) and stop-sign heads on the camera's unique features.

Training loss: L1 to the expert's waypoints (after label surgery: expert plans that run a red
light become standing still) + the red-light, curvature-speed and stop-sign penalties with
lambda = (0.5, 0.05, 0.5) + 0.5 front segmentation + 0.5 BEV segmentation (each with a 5e-4 KL to
N(0, I)) + 0.5 traffic light + 0.5 stop sign + 0.1 alignment (eta as the official code).

Not carried over: the official code's third decoder (camera-unique latent -> BEV road lines) and
its Gaussian, since the simulator has no road-line class, and the unused LiDAR-unique extractor.
Gaussian latents are sampled while training and replaced by their means in eval mode, unless
``sample_latent`` (the ``pcsg_sampled`` drive variant of the ``pcsg`` checkpoint): then they are
sampled on every forward pass, as the official agent drives and is attacked, each batch row from
its episode's generator (:func:`robustdrive.models.driver.drawing_from`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from robustdrive.models import losses as L
from robustdrive.models._registry import register_model
from robustdrive.models.controllers import PIDConfig, PIDController
from robustdrive.models.encoders import PooledEncoder, make_encoder
from robustdrive.models.heads import MLP, GaussianHead, GRUWaypointDecoder, LatentSegDecoder, sample_gaussian
from robustdrive.models.policy import DrivingPolicy, preset_config
from robustdrive.sim.sensors import SensorConfig
from robustdrive.sim.world import EgoDynamics

N_SEG_CLASSES = 4  # drivable, non-drivable, objects, other
N_LIGHT_CLASSES = 4  # none, red, yellow, green


@dataclass(frozen=True)
class PCSGConfig:
    """Architecture and loss of P-CSG; the defaults are the ``cpu`` preset."""

    image_encoder: str = "lite"  # "lite" or "resnet50"
    lidar_encoder: str = "lite"  # "lite" or "resnet18"
    lite_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # ResNet-lite stage widths, channels
    feat_dim: int = 128  # per-modality embedding (paper 512)
    extract_dim: int = 64  # shared/unique extractor width (paper 256)
    z_dim: int = 32  # Gaussian latent dimension (paper 128)
    join_dims: tuple[int, ...] = (128, 64)  # join MLP widths after its input; last = GRU hidden (paper 512, 256, 128, 64)
    aux_dims: tuple[int, ...] = (32,)  # hidden widths of the traffic-light and stop-sign MLPs (paper 128, 64, 32)
    decoder_channels: tuple[int, ...] = (32, 16, 16, 8)  # ConvTranspose widths; one x2 upsampling each (paper 64, 32, 16, 8, 4)
    seg_downsample: int = 2  # decoders predict at sensor size / this (labels are subsampled to match)
    csg: bool = True  # cross semantics generation: shared Gaussians, cross decoders, alignment, merged latent
    lambda_red: float = 0.5  # lambda_1, red-light penalty weight
    lambda_speed: float = 0.05  # lambda_2, curvature-speed penalty weight
    lambda_stop: float = 0.5  # lambda_3, stop-sign penalty weight
    label_surgery: bool = True  # expert plans that run a red light become all-zero targets
    eps_speed_mps: float = 2.5  # speed allowed in curves without penalty, m/s
    eps_stop_mps: float = 1.5  # speed allowed in a stop-sign zone without penalty, m/s
    ego_half_length_m: float = EgoDynamics().length_m / 2  # front bumper ahead of the ego centre, m
    w_front: float = 0.5  # eta: LiDAR latent -> camera segmentation
    w_bev: float = 0.5  # eta: camera latent -> BEV segmentation
    w_light: float = 0.5  # eta: traffic-light classification
    w_stop: float = 0.5  # eta: stop-sign classification
    w_align: float = 0.1  # eta: contrastive alignment
    kl_weight: float = 5e-4  # KL(q || N(0, I)) added to each segmentation loss
    align_margin: float = 0.01  # contrastive margin on the symmetric KL
    align_form: str = "official"  # "official" (batch-roll negatives) or "paper" (Eq. (5) matrix mean)
    seg_class_weights: tuple[float, ...] = (1.0, 1.0, 5.0, 1.0)  # CE weights of the 4 classes (objects x5, as [5, 1, 1])
    light_class_weights: tuple[float, ...] = (1.0, 4.0, 4.0, 8.0)  # none, red, yellow, green (official [4, 8, 1])
    stop_pos_weight: float = 5.0  # BCE weight of stop-sign positives (official [5, 1])
    official_logvar_quirk: bool = False  # reproduce the official in-place exp_(): KL and alignment see variance as log-variance
    controller: PIDConfig = field(default_factory=PIDConfig.pcsg)  # P-CSG's PID and creep
    sample_latent: bool = False  # eval mode samples the Gaussian latents (as the official agent) instead of taking their means
    input_levels: int = 0  # camera rounded to this many levels per channel before the encoder, a zero-gradient step (0: off)


PAPER = {"image_encoder": "resnet50", "lidar_encoder": "resnet18", "feat_dim": 512, "extract_dim": 256, "z_dim": 128,
         "join_dims": (512, 256, 128, 64), "aux_dims": (128, 64, 32), "decoder_channels": (64, 32, 16, 8, 4), "seg_downsample": 1}
PAPER_SENSORS = SensorConfig(camera_height_px=160, camera_width_px=768, camera_fov_deg=120.0, bev_height_px=256, bev_width_px=256)
# one wide camera stands in for the paper's stitched 3 x 160 x 768 front/left/right view; BEV at 8 px/m


class PCSG(DrivingPolicy):
    """The P-CSG policy (all parts of the paper; ``csg=False`` is the "No CSG" ablation)."""

    family = "pcsg"

    def __init__(self, name: str, cfg: PCSGConfig, sensors: SensorConfig, preset: str):
        super().__init__(name, sensors, preset, cfg)
        f, e, z = cfg.feat_dim, cfg.extract_dim, cfg.z_dim
        self.image = PooledEncoder(make_encoder(cfg.image_encoder, 3, cfg.lite_widths), f)
        self.lidar = PooledEncoder(make_encoder(cfg.lidar_encoder, 2, cfg.lite_widths), f)
        self.rgb_unique = MLP([f, e, e], last_act=True)
        if cfg.csg:
            self.rgb_shared = MLP([f, e, e], last_act=True)
            self.lidar_shared = MLP([f, e, e], last_act=True)
            self.gauss_rgb = GaussianHead(e, z)
            self.gauss_lidar = GaussianHead(e, z)
            ds = cfg.seg_downsample
            self.front_size = (sensors.camera_height_px // ds, sensors.camera_width_px // ds)
            self.bev_size = (sensors.bev_height_px // ds, sensors.bev_width_px // ds)
            self.front_decoder = LatentSegDecoder(z, N_SEG_CLASSES, self.front_size, cfg.decoder_channels)
            self.bev_decoder = LatentSegDecoder(z, N_SEG_CLASSES, self.bev_size, cfg.decoder_channels)
        self.light_head = MLP([e, *cfg.aux_dims, N_LIGHT_CLASSES])
        self.stop_head = MLP([e, *cfg.aux_dims, 1])
        join_in = 2 * f + 4 + (z if cfg.csg else 0)
        self.join = MLP([join_in, *cfg.join_dims], last_act=True)
        self.decoder = GRUWaypointDecoder(cfg.join_dims[-1], 4, goal="sum")
        self.register_buffer("seg_w", torch.tensor(cfg.seg_class_weights), persistent=False)
        self.register_buffer("light_w", torch.tensor(cfg.light_class_weights), persistent=False)

    @property
    def randomness(self) -> str | None:
        return "Gaussian latents sampled on every forward pass" if self.config.csg and self.config.sample_latent else None

    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        cfg = self.config
        sample = self.training or cfg.sample_latent
        rgb = feats["rgb"]
        if cfg.input_levels:
            rgb = torch.round(rgb * (cfg.input_levels - 1)) / (cfg.input_levels - 1)  # d/drgb = 0 almost everywhere
        img = self.image(self.normalize_rgb(rgb))
        lid = self.lidar(feats["lidar_bev"])
        meas = torch.cat([feats["speed"][:, None], feats["prev_control"]], dim=1)
        unique = self.rgb_unique(img)
        out: dict[str, Tensor] = {}
        parts = [img, lid, meas]
        if cfg.csg:
            mu_r, lv_r = self.gauss_rgb(self.rgb_shared(img))
            mu_l, lv_l = self.gauss_lidar(self.lidar_shared(lid))
            var_r, var_l = lv_r.exp(), lv_l.exp()
            mu_s, var_s = L.merge_gaussians(mu_r, var_r, mu_l, var_l)
            parts.append(sample_gaussian(mu_s, var_s, sample, self.generators))
            out.update(mu_rgb=mu_r, logvar_rgb=lv_r, mu_lidar=mu_l, logvar_lidar=lv_l, mu_shared=mu_s, var_shared=var_s)
            if aux:
                out["seg_front"] = self.front_decoder(sample_gaussian(mu_l, var_l, sample, self.generators))
                out["seg_bev"] = self.bev_decoder(sample_gaussian(mu_r, var_r, sample, self.generators))
        light = self.light_head(unique)
        p_light = light.softmax(dim=1)
        out["light"] = light
        out["stop_sign"] = self.stop_head(unique)[:, 0]
        out["p_red"] = p_light[:, L.LIGHT_RED] + p_light[:, L.LIGHT_YELLOW]
        out["p_stop"] = torch.sigmoid(out["stop_sign"])
        out["waypoints"] = self.decoder(self.join(torch.cat(parts, dim=1)), feats["target_point"])
        return out

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        cfg = self.config
        wp = out["waypoints"]
        light, stop_x = batch["light_state"].long(), batch["stop_line_x"].float()
        target = batch["waypoints"].float()
        if cfg.label_surgery:
            target, _ = L.label_surgery(target, light, stop_x, cfg.ego_half_length_m)
        terms = {
            "wp": L.waypoint_l1(wp, target),
            "red": cfg.lambda_red * L.red_light_penalty(wp, light, stop_x, cfg.ego_half_length_m),
            "speed": cfg.lambda_speed * L.speed_penalty(wp, batch["headings"].float(), cfg.eps_speed_mps),
            "stop": cfg.lambda_stop * L.stop_sign_penalty(wp, batch["stop_sign"].float(), cfg.eps_stop_mps),
            "light": cfg.w_light * F.cross_entropy(out["light"], light, weight=self.light_w),
            "stop_sign": cfg.w_stop * L.weighted_bce(out["stop_sign"], batch["stop_sign"].float(), cfg.stop_pos_weight),
        }
        if cfg.csg:
            lv_r, lv_l = out["logvar_rgb"], out["logvar_lidar"]
            if cfg.official_logvar_quirk:
                lv_r, lv_l = lv_r.exp(), lv_l.exp()
            front_gt = L.resize_labels(batch["seg_front"], self.front_size)
            bev_gt = L.resize_labels(batch["seg_bev"], self.bev_size)
            terms["front"] = cfg.w_front * (F.cross_entropy(out["seg_front"], front_gt, weight=self.seg_w)
                                            + cfg.kl_weight * L.kl_standard_normal(out["mu_lidar"], lv_l))
            terms["bev"] = cfg.w_bev * (F.cross_entropy(out["seg_bev"], bev_gt, weight=self.seg_w)
                                        + cfg.kl_weight * L.kl_standard_normal(out["mu_rgb"], lv_r))
            terms["align"] = cfg.w_align * L.contrastive_alignment(out["mu_lidar"], lv_l, out["mu_rgb"], lv_r,
                                                                   cfg.align_margin, cfg.align_form)
        terms["total"] = torch.stack(list(terms.values())).sum()
        return terms

    def controller(self) -> PIDController:
        return PIDController(self.config.controller, self.sensors, self.control_dt)


def build_pcsg(name: str, preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None,
               **overrides: Any) -> PCSG:
    """A P-CSG model for ``preset`` ("cpu" or "paper") with config ``overrides``."""
    cfg, sensors = preset_config(PCSGConfig(), preset, PAPER, overrides, sensors, PAPER_SENSORS)
    return PCSG(name, cfg, sensors, preset)


ABLATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "pcsg": ("P-CSG, the paper's full model (lambda = 0.5, 0.05, 0.5).", {}),
    "pcsg_no_csg": (("Ablation 'No CSG': no shared extractors, Gaussians, cross decoders, alignment or merged latent "
                    "(the traffic-light and stop-sign heads keep the camera's unique extractor)."), {"csg": False}),
    "pcsg_no_penalty": ("Ablation 'No Penalty': lambda = 0 and no label surgery (plain imitation).",
                        {"lambda_red": 0.0, "lambda_speed": 0.0, "lambda_stop": 0.0, "label_surgery": False}),
    "pcsg_lambda1_0.3": ("Table 3: red-light penalty weight lambda_1 = 0.3.", {"lambda_red": 0.3}),
    "pcsg_lambda1_0.7": ("Table 3: red-light penalty weight lambda_1 = 0.7.", {"lambda_red": 0.7}),
    "pcsg_lambda2_0.03": ("Table 3: curvature-speed penalty weight lambda_2 = 0.03.", {"lambda_speed": 0.03}),
    "pcsg_lambda2_0.07": ("Table 3: curvature-speed penalty weight lambda_2 = 0.07.", {"lambda_speed": 0.07}),
    "pcsg_lambda3_0.3": ("Table 3: stop-sign penalty weight lambda_3 = 0.3.", {"lambda_stop": 0.3}),
    "pcsg_lambda3_0.7": ("Table 3: stop-sign penalty weight lambda_3 = 0.7.", {"lambda_stop": 0.7}),
}


def _register(name: str, doc: str, fixed: dict[str, Any]) -> None:
    def factory(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> PCSG:
        return build_pcsg(name, preset, sensors, **{**fixed, **overrides})

    factory.__doc__ = doc
    factory.__name__ = factory.__qualname__ = name
    register_model(factory, name=name)


for _name, (_doc, _fixed) in ABLATIONS.items():
    _register(_name, _doc, _fixed)


@register_model
def pcsg_sampled(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> PCSG:
    """P-CSG as the official agent drives and is attacked: the ``pcsg`` network (its checkpoint,
    ``_zoo.SHARED_WEIGHTS``) with its Gaussian latents sampled on every forward pass in eval mode,
    each episode from its own seeded generator. Attack it with EOT (``eot=N``)."""
    return build_pcsg("pcsg_sampled", preset, sensors, **{**overrides, "sample_latent": True})


@register_model
def pcsg_quantized(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> PCSG:
    """The ``pcsg`` network (its checkpoint, ``_zoo.SHARED_WEIGHTS``) behind a bit-depth reduction
    of its camera to 8 bits, the camera's own depth: it drives exactly as ``pcsg`` (every clean
    image is already on the grid) but the rounding's gradient is zero, so FGSM and PGD see none and
    do nothing while an eps-0.01 perturbation still survives the rounding. A gradient-masking
    "defence" (bit-depth reduction, Xu et al. 2018; obfuscated gradients, Athalye et al. 2018) for
    the report's sanity checks to catch: a zero objective gain, noise or Square stronger than FGSM."""
    return build_pcsg("pcsg_quantized", preset, sensors, **{**overrides, "input_levels": 256})

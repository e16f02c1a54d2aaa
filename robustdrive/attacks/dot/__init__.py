"""The Dot attack: an optimised translucent sticker on the camera lens (Li, Schmidt, Kolter 2019), as
the P-CSG authors used it (DESIGN §7, reference/attacks.md §1 and spec (a)), and its random control.

A sticker is K dots fixed in sensor coordinates, applied to the raw camera image ``feats["rgb"]``
(B, 3, H, W) in [0, 1], before the model's normalisation. Dot k has a centre c_k (row, col in
[0, 1], pixel = c * (H - 1, W - 1)), a colour g_k in [0, 1]^3, an opacity alpha_k, a radius r_k
(px) and a falloff beta_k; its alpha mask and the blend, in index order, are

    m_k(p) = alpha_k * exp(-(((||p - c_k||^2 + 1e-6) / r_k^2) ** beta_k))
    x <- (1 - m_k) * x + m_k * g_k

a convex combination, so the image stays in [0, 1] and zero opacity returns it unchanged.

* ``dot`` (:class:`Dot`): universal, one sticker for every frame. :meth:`Dot.fit` ascends the
  ``expert_l1`` objective (mean |w - w*| to the expert's waypoint label, attacks.losses) over logged
  frames of the training towns, with Adam on unconstrained u (each bounded parameter is
  ``lo + (hi - lo) * sigmoid(u)``), and keeps the epoch that is best on route-held-out frames.
  Presets: ``pcsg`` (default; the P-CSG authors' bounds: alpha <= 0.3, r <= 25 px at 160 rows,
  scaled by H / 160 -- 10 px on our 64-row camera -- r >= 2 px; centres, colours, alpha and r fitted)
  and ``li2019`` (alpha fixed 0.9, r fixed at the same r_max; centres and colours fitted). beta is 2
  unless ``optimize_beta`` (then fitted in [0.5, 2]).
* ``random_dots`` (:class:`RandomDots`): the control, K dots with parameters uniform within the same
  bounds, drawn once per episode from its random stream (:class:`~robustdrive.attacks.base.AttackState`).

Stickers for the zoo live in the top-level ``attacks/dots/<model>.json`` (with a preview PNG and the
loss curve beside it). :func:`robustdrive.pipelines.dots.sticker_for` returns the committed one or
fits and caches it (fitting reads collected data, so it sits in the pipelines layer); fit them all
(one CPU thread, about 1-3 min each) with::

    robustdrive dots fit --model pcsg pcsg_no_penalty pcsg_no_csg interfuser \\
        transfuser latefusion --data data/train --frames 3000 --epochs 5 --threads 1
    robustdrive dots show          # fitted vs initial vs random dots, held-out

A fitted sticker rebuilds from its spec alone: ``create_attack(**Dot.load(p).to_spec())``, or
``create_attack("dot", path=p)``.

The package, one concern a module: :mod:`~robustdrive.attacks.dot.sticker` (the dots, their bounds,
masks, blend and parametrisation), :mod:`~robustdrive.attacks.dot.frames` (logged frames),
:mod:`~robustdrive.attacks.dot.fit` (objectives, the fitting loop, the held-out controls),
:mod:`~robustdrive.attacks.dot.attack` (the two attacks and their configs),
:mod:`~robustdrive.attacks.dot.files` (sticker JSON, where the zoo's stickers are kept) and
:mod:`~robustdrive.attacks.dot.plots` (preview and loss-curve figures).
"""


from __future__ import annotations

from robustdrive.attacks.dot.attack import (
    Dot,
    DotConfig,
    RandomDots,
    RandomDotsConfig,
)
from robustdrive.attacks.dot.files import (
    DOTS_DIR,
    FORMAT,
    StaleStickerError,
    model_info,
    read_sticker_json,
    stale_error,
    stale_reason,
    sticker_path,
)
from robustdrive.attacks.dot.fit import (
    EOT_ALPHA_SCALE,
    EOT_BLUR_SIGMA_PX,
    EOT_BRIGHTNESS,
    EOT_JITTER_PX,
    FIT_PRESETS,
    OBJECTIVES,
    OPTIMIZERS,
    FitResult,
    compare,
    fit_dots,
    fit_objective,
    held_out_objective,
)
from robustdrive.attacks.dot.frames import (
    LABEL,
    FrameSet,
    as_frames,
)
from robustdrive.attacks.dot.plots import (
    plot_curve,
    plot_preview,
)
from robustdrive.attacks.dot.sticker import (
    BETA_BOUNDS,
    BETA_DEFAULT,
    DIST_EPS,
    INIT_COLOR,
    INIT_FRACTION,
    INIT_GRID,
    LI2019_ALPHA,
    PARAM_NAMES,
    PCSG_ALPHA_MAX,
    PRESETS,
    R_MAX_REF_PX,
    R_MIN_PX,
    REFERENCE_ROWS,
    Bounds,
    DotParametrisation,
    Sticker,
    blend,
    blend_masks,
    dot_bounds,
    dot_masks,
    gaussian_blur_masks,
)

__all__ = [
    "BETA_BOUNDS", "BETA_DEFAULT", "Bounds", "DIST_EPS", "DOTS_DIR", "Dot", "DotConfig", "DotParametrisation",
    "EOT_ALPHA_SCALE", "EOT_BLUR_SIGMA_PX", "EOT_BRIGHTNESS", "EOT_JITTER_PX", "FIT_PRESETS", "FORMAT", "FitResult",
    "FrameSet", "INIT_COLOR", "INIT_FRACTION", "INIT_GRID", "LABEL", "LI2019_ALPHA", "OBJECTIVES", "OPTIMIZERS",
    "PARAM_NAMES", "PCSG_ALPHA_MAX", "PRESETS", "REFERENCE_ROWS", "R_MAX_REF_PX", "R_MIN_PX", "RandomDots",
    "RandomDotsConfig", "Sticker", "as_frames", "blend", "blend_masks", "compare", "dot_bounds", "dot_masks",
    "fit_dots", "fit_objective", "gaussian_blur_masks", "held_out_objective", "model_info", "plot_curve",
    "plot_preview", "read_sticker_json", "StaleStickerError", "stale_error", "stale_reason", "sticker_path",
]

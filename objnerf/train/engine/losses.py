"""The training loss, one equation a function (paper, Method; ours marked as such).

Each function takes explicit per-ray tensors of one batch of ``R`` rays and returns the term's
*sum* over the batch; the trainer divides by the batch size, so that the loss is the paper's
sums as means over the rays drawn.

- :func:`photometric_error`: ``||e_rgb(r)||_2`` per ray (the paper's eq. for ``L_rgb``);
- :func:`huber_colour_error`: Instant-NGP's colour loss, which the paper's code extended;
- :func:`depth_supervised`: which rays the depth term sees (``R_p``, depth known, ``T_N < 1e-4``);
- :func:`depth_error`: ``|D_hat(r) - d_gt(r)|`` on those rays (``L_depth``);
- :func:`surface_colour_error` (ours): the colour where the ray ends against the pixel colour,
  on positive rays, without the background and without pushing the opacity;
- :func:`positive_opacity_error` (ours): ``-log O`` on positive rays, whose gradient does not
  vanish where the field went empty;
- :func:`total_loss`: their weighted sum over a batch, as the trainer takes it;
- :func:`robust_ray_weights` (ours, ``train.robust_masks``): which rays the loss ignores
  because their mask label is probably wrong.
"""

from __future__ import annotations

import torch

from objnerf.train.renderer import RenderedRays


def photometric_error(colour: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``||C_hat(r) - c(r)||_2`` per ray (R x 3 -> R). ``c(r)`` is the pixel colour on positive
    rays and the ray's random background colour on negative rays (masked rays are never drawn).

    The root has a tiny floor so that its gradient is finite at a perfect fit.

    >>> photometric_error(torch.tensor([[0.3, 0.4, 0.0]]), torch.zeros(1, 3)).tolist()
    [0.5]
    """
    return torch.sqrt(((colour - target) ** 2).sum(-1) + 1e-10)


HUBER_DELTA = 0.1  # Instant-NGP's huber_loss(target, prediction, 0.1f) / 5.0f (nerf_device.cuh)


def huber_colour_error(colour: torch.Tensor, target: torch.Tensor, delta: float = HUBER_DELTA) -> torch.Tensor:
    """Instant-NGP's colour loss (``configs/nerf/base.json``: ``"loss": "Huber"``), per ray
    (R x 3 -> R): for each channel's error ``x``, ``x^2 / (2 delta)`` where ``|x| <= delta``, else
    ``|x| - delta / 2``, divided by 5 and summed over the channels. Near a fit it is a squared
    error; far from one, each channel's pull is capped.

    >>> round(float(huber_colour_error(torch.tensor([[0.05, 0.5, 0.0]]), torch.zeros(1, 3))), 6)  # (0.0125 + 0.45) / 5
    0.0925
    """
    error = (colour - target).abs()
    per_channel = torch.where(error <= delta, 0.5 / delta * error**2, error - 0.5 * delta)
    return per_channel.sum(-1) / 5.0


def colour_error(colour: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """The colour term a ray pays, by ``train.rgb_loss``: ``norm`` (:func:`photometric_error`)
    or ``huber`` (:func:`huber_colour_error`)."""
    if kind == "norm":
        return photometric_error(colour, target)
    if kind == "huber":
        return huber_colour_error(colour, target)
    raise ValueError(f"unknown rgb_loss {kind!r}; allowed: norm, huber")


def depth_supervised(positive: torch.Tensor, true_depth_z: torch.Tensor, final_transmittance: torch.Tensor,
                     max_transmittance: float) -> torch.Tensor:
    """The rays ``R_d`` of the depth term: positive, with a known depth (``d_gt > 0``), and
    nearly opaque (``T_N < max_transmittance``; the paper's threshold is ``1e-4``). Not
    differentiable: it only selects.

    >>> depth_supervised(torch.tensor([True, True, True, False]), torch.tensor([0.5, 0.0, 0.5, 0.5]),
    ...                  torch.tensor([1e-5, 1e-5, 0.2, 1e-5]), 1e-4).tolist()
    [True, False, False, False]
    """
    return positive & (true_depth_z > 0) & (final_transmittance.detach() < max_transmittance)


def depth_error(rendered_distance: torch.Tensor, true_distance: torch.Tensor, supervised: torch.Tensor) -> torch.Tensor:
    """``|D_hat(r) - d_gt(r)|`` on the supervised rays, 0 elsewhere (R). Both distances are
    along the unit ray (``D_hat = sum_i w_i t_i``, unnormalised as in the paper; ``d_gt`` is the
    z-depth divided by the cosine to the camera axis).

    >>> depth_error(torch.tensor([1.0, 2.0]), torch.tensor([1.5, 0.0]), torch.tensor([True, False])).tolist()
    [0.5, 0.0]
    """
    return (rendered_distance - true_distance).abs() * supervised


def surface_colour_error(surface_colour: torch.Tensor, target: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """Ours: ``||c_surf(r) - c(r)||_2`` on positive rays, 0 elsewhere (R), where
    ``c_surf = sum_i (w_i / O) c_i`` with the normalised weights held fixed
    (:func:`~objnerf.train.renderer.render_rays` computes it): the colour where the ray ends, as
    if the ray ended for sure.

    Why: the paper composites every ray over a random background, ``C_hat = sum w_i c_i +
    T_N c_random``. Early in training the object is half transparent, and for a dark pixel
    (``c < T_N E[c_random] = T_N / 2``) the colour that best explains it is below 0: the
    colour MLP's sigmoid is driven into saturation, where its gradient vanishes. Once every
    colour is black, a half-transparent fog (opacity ``1 - 1.5 c``) minimises the paper's loss,
    and nothing in it moves the field out: the dark box of ``tests/analytic_scene.py`` trains to
    IoU 0.68 this way. This term asks the surface colour for the pixel colour whatever the
    opacity and the background are, so the sigmoid stays where the pixel colours are. It
    never pushes the opacity (the weights are constants in it); its gradient reaches the shared
    encoding only through the geometry features the colour MLP reads, as the colour term's does.

    >>> error = surface_colour_error(torch.tensor([[0.2, 0.2, 0.5], [0.9, 0.9, 0.9]]), torch.full((2, 3), 0.2),
    ...                              torch.tensor([True, False]))
    >>> [round(e, 4) for e in error.tolist()]  # a negative ray adds nothing
    [0.3, 0.0]
    """
    return photometric_error(surface_colour, target) * positive


def positive_opacity_error(opacity: torch.Tensor, positive: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Ours: ``-log(O(r) + eps)`` on positive rays, 0 elsewhere (R): the log-likelihood that a
    ray the mask says hits the object does hit it.

    Why: with ``sigma = exp(x)``, every term of the paper's loss reaches a raw density ``x``
    through ``dO/dx``, which is about ``O`` itself where the field is nearly empty (``O = 1 -
    exp(-sum sigma_i delta_i) ~ sum exp(x_i) delta_i``). Early in training the negative rays
    (19 in 20 on the bluebell) empty the whole box within 30 steps; a bulky part comes back, but
    a thin one, whose few positive rays are outnumbered by the negative rays between its stems,
    stays at ``O ~ 1e-6`` for good: its gradient is a millionth of what it needs. Here
    ``d(-log O)/dx ~ 1`` however empty the ray is, so the positive rays pull the density back
    (``docs/design.md``, "The positive-opacity term", has the measurements). ``eps`` keeps the
    term finite on a ray that marched no sample.

    >>> error = positive_opacity_error(torch.tensor([1.0, 0.5, 0.5]), torch.tensor([True, True, False]))
    >>> [round(e, 4) for e in error.tolist()]  # an opaque ray costs nothing, a negative ray adds nothing
    [-0.0, 0.6931, 0.0]
    """
    return -torch.log(opacity + eps) * positive


def total_loss(out: RenderedRays, positive: torch.Tensor, pixel_colour: torch.Tensor, background: torch.Tensor,
               true_distance: torch.Tensor | None, weights, batch_size: int,
               ray_weights: torch.Tensor | None = None, robust=None) -> torch.Tensor:
    """``(sum_R ||e_rgb|| + w_depth sum_{R_d} |e_depth| + w_surf sum_{R_p} ||e_surf||
    + w_opacity sum_{R_p} -log O) / batch_size``.

    ``out``: the rendered batch; ``positive``: which rays are positive (the rest negative);
    ``pixel_colour`` and ``background`` (R x 3): the targets of positive and negative rays;
    ``true_distance``: the true distance along each unit ray (z-depth / cos theta, 0 where
    unknown), or None without depth supervision; ``weights``: the ``train`` config
    (``depth_weight``, ``depth_max_transmittance``, ``surface_colour_weight``,
    ``positive_opacity_weight``).
    ``batch_size``: the rays drawn, including any that missed the box. ``ray_weights`` (R):
    importance weights of a stratified draw (:func:`stratified_ray_weights`), every term of a
    ray multiplied by its weight; None for a uniform draw (all 1). ``robust``: the
    ``train.robust`` settings while the mask-robust mode is on (:func:`robust_ray_weights`),
    else None.
    """
    target = torch.where(positive[:, None], pixel_colour, background)
    per_ray = colour_error(out.colour, target, weights.rgb_loss)
    if weights.surface_colour_weight > 0:
        per_ray = per_ray + weights.surface_colour_weight * surface_colour_error(out.surface_colour, pixel_colour, positive)
    if weights.positive_opacity_weight > 0:
        per_ray = per_ray + weights.positive_opacity_weight * positive_opacity_error(out.opacity, positive)
    if true_distance is not None:
        supervised = depth_supervised(positive, true_distance, out.final_transmittance, weights.depth_max_transmittance)
        per_ray = per_ray + weights.depth_weight * depth_error(out.depth, true_distance, supervised)
    if ray_weights is not None:
        per_ray = per_ray * ray_weights
    if robust is not None:
        per_ray = per_ray * robust_ray_weights(out.opacity, positive, per_ray, robust)
    return per_ray.sum() / batch_size


def robust_ray_weights(opacity: torch.Tensor, positive: torch.Tensor, per_ray_loss: torch.Tensor, settings) -> torch.Tensor:
    """Ours: 1 for the rays the loss keeps, 0 for those whose mask label is probably wrong
    (R; not differentiable). A 2D segmenter's errors differ from view to view, while the field
    is fitted to every view at once, so where most views agree it holds the truth and a label
    that contradicts it stands alone. ``settings.method``:

    - ``agreement``: ignore a positive ray the field renders nearly empty (opacity below
      ``empty_opacity``, 0.1) and a negative one it renders solid enough (above
      ``solid_opacity``, 0.3: README, "Mask-robust training", has the measurements).
      The ray is not given the other label: that would let one view's error and the field's
      guess together carve the object; ignored, it simply stops voting (vMAP's "unknown").
    - ``trimmed``: keep the ``inlier_quantile`` of the batch with the smallest loss (RobustNeRF's
      trimmed loss, per ray).

    >>> from types import SimpleNamespace as S
    >>> rule = S(method="agreement", empty_opacity=0.1, solid_opacity=0.9)
    >>> robust_ray_weights(torch.tensor([0.02, 0.5, 0.97, 0.5]), torch.tensor([True, True, False, False]),
    ...                    torch.zeros(4), rule).tolist()  # a positive ray rendered empty, a negative one solid
    [0.0, 1.0, 0.0, 1.0]
    >>> robust_ray_weights(torch.zeros(4), torch.ones(4, dtype=torch.bool), torch.tensor([0.1, 3.0, 0.2, 0.3]),
    ...                    S(method="trimmed", inlier_quantile=0.75)).tolist()
    [1.0, 0.0, 1.0, 1.0]
    """
    if settings.method == "agreement":
        opacity = opacity.detach()
        disputed = torch.where(positive, opacity < settings.empty_opacity, opacity > settings.solid_opacity)
        return (~disputed).to(per_ray_loss.dtype)
    if settings.method == "trimmed":
        loss = per_ray_loss.detach()
        if len(loss) == 0:
            return torch.ones_like(loss)
        kept = max(1, int(round(settings.inlier_quantile * len(loss))))
        limit = torch.kthvalue(loss, kept).values
        return (loss <= limit).to(loss.dtype)
    raise ValueError(f"unknown robust method {settings.method!r}; allowed: agreement, trimmed")


def stratified_ray_weights(positive: torch.Tensor, positive_share: float, positive_fraction: float) -> torch.Tensor:
    """Importance weights that keep the loss the paper's when a batch holds a fixed fraction
    ``f`` of positive rays while the pool holds a share ``s`` (ours, ``train.positive_fraction``):
    a positive ray weighs ``s / f``, a negative one ``(1 - s) / (1 - f)``, so the expected loss
    of a batch is that of a uniform draw from the pool. The gain: each step touches the
    object's own cells ``f / s`` times as often (the pool of the cup at 320x240 is 9 % positive).

    >>> stratified_ray_weights(torch.tensor([True, False]), 0.1, 0.5).tolist()
    [0.20000000298023224, 1.7999999523162842]
    """
    return torch.where(positive, positive_share / positive_fraction, (1 - positive_share) / (1 - positive_fraction))

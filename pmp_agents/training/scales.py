"""Normalisation of the nets from counted data (ours): state, costate and output scales.

The scales come from a few constant-control rollouts of train states in the true system
(counted; their states over the first ``_SCALE_WINDOW`` control steps set the scales),
values of ``f`` and forward differences of ``f`` in ``u`` at states of those rollouts
(counted), and the declared costs (free). Nothing else of the true system is used.
"""

from __future__ import annotations

import torch

from pmp_agents.envs.access import SystemAccess

__all__ = ["control_span", "fit_scales", "scale_cost"]

#: constant controls of the scale rollouts: the box point of least control cost ``c``, then
#: ``c ± span`` (:func:`control_span`)
_CONTROLS = (0.0, 1.0, -1.0)
_ROLLOUT_STATES = 16
#: state-steps of each scale rollout batch: 16 states up to ``N = 64`` control steps, fewer
#: (at least 2) beyond, so that the fit's counted cost does not grow with ``N``
_ROLLOUT_STATE_STEPS = 1024
_PROBE_STATES = 256
#: control steps of each scale rollout whose states set the scales (all of them up to
#: ``N = 64``): over longer horizons a constant control drifts far beyond where any path
#: goes (``MountainCarLong-cont``: over the periodic hills, a position scale of 9.3 where the
#: optimal paths span ``x ∈ [−1.44, 2.18]``), and a row that varies across the paths' region
#: (``v̇ = −0.0025 cos 3x``) is then a high-frequency function of the normalised input
#: that the fit does not reach (``docs/neural_pmp_generality.md``, session 16)
_SCALE_WINDOW = 64


def _rollout_states(access: SystemAccess, pool_size: int, batch_size: int) -> int:
    """Train states of the scale rollouts: ``min(16, batch, pool, max(2, 1024 // N))``."""
    by_steps = max(2, _ROLLOUT_STATE_STEPS // max(access.num_steps, 1))
    return max(1, min(_ROLLOUT_STATES, pool_size, batch_size, by_steps))


def scale_cost(access: SystemAccess, pool_size: int, batch_size: int = _ROLLOUT_STATES) -> int:
    """Counted evaluations of :func:`fit_scales` (an upper bound)."""
    states = _rollout_states(access, pool_size, batch_size)
    rollouts = len(_CONTROLS) * states * access.num_steps * access.evaluations_per_step
    probes = min(_PROBE_STATES, len(_CONTROLS) * states * (access.num_steps + 1))
    return rollouts + probes * (access.control_dim + 1)


def _floor(x: torch.Tensor, rel: float = 1e-3, eps: float = 1e-12) -> torch.Tensor:
    """``x`` with components below ``rel·max(x)`` raised to it (no division by ~0)."""
    return x.clamp_min(rel * float(x.max()) + eps)


def control_span(
    access: SystemAccess, cost_zero: float, centre: torch.Tensor, starts: torch.Tensor
) -> torch.Tensor:
    """Half-width ``[m]`` of the controls that can matter: ``min(half box, √(J₀ / (T·R_i)))``.

    With a running cost ``l = l₀(q) + Σ R_i u_i²`` and ``l₀, g ≥ 0``, the optimal control of a
    state spends at most its zero-control cost ``J₀`` on control, ``∫ R_i u_i² dt ≤ J₀``, so
    its RMS over the horizon is at most ``√(J₀ / (T·R_i))``; ``J₀`` is the mean cost of the
    zero-control scale rollouts. ``R_i`` is the declared ``control_weights`` or, without
    them, the declared running cost's curvature at the box point ``c`` of least control cost
    (free), measured at ``starts [B, n]``. A component with no such bound keeps the box.

    :param cost_zero: mean zero-control cost ``J₀`` (≥ 0).
    :param centre: ``c`` ``[m]``.
    """
    lo, hi = (b.reshape(-1) for b in access.control_bounds(starts))
    half = 0.5 * (hi - lo)
    if access.control_weights is not None:
        r = torch.as_tensor(access.control_weights, dtype=half.dtype)
    else:  # curvature of l in each u_i over half the box, from the declared cost
        c = centre[None].expand(starts.shape[0], -1)
        base = access.running_cost(starts, c).detach()
        r = torch.stack([
            ((access.running_cost(starts, (c + step).clamp(lo, hi)).detach() - base).mean()
             / float(half[i]) ** 2)
            for i, step in enumerate(torch.diag(half))
        ]).clamp_min(0.0)  # fmt: skip
    bound = (max(cost_zero, 0.0) / (access.horizon * r.clamp_min(1e-300))).sqrt()
    span = torch.where(r > 0, torch.minimum(half, bound), half)
    return span.clamp_min(1e-6 * float(half.max()))


def fit_scales(
    access: SystemAccess,
    pool: torch.Tensor,
    policy,
    generator: torch.Generator,
    batch_size: int = _ROLLOUT_STATES,
):
    """Set the fixed input/output scales of every net of ``policy`` from counted data.

    :param access: the counted view of the true system.
    :param pool: train states ``[P, n]``.
    :param policy: the :class:`~pmp_agents.policies.HamiltonianPolicy`.
    :param generator: draws the states (reproducible with the model's seed).
    :param batch_size: the model's batch size: at most that many rollout states (and 16,
        and ``max(2, 1024 // N)`` at ``N`` control steps).
    :return: the control span ``[m]`` (:func:`control_span`), also stored in
        ``policy.control_span``.
    """
    n = access.state_dim
    k = _rollout_states(access, pool.shape[0], batch_size)
    pick = torch.randperm(pool.shape[0], generator=generator)[:k]
    starts = pool[pick]
    lo, hi = access.control_bounds(starts)
    centre = torch.zeros_like(lo).clamp(lo, hi)  # [m]: the box point of least control cost
    states, span = [], None
    for frac in _CONTROLS:  # 0 first: its cost J₀ sets the span of the other two
        u = centre if frac == 0.0 else (centre + frac * span).clamp(lo, hi)
        u = u.expand(starts.shape[0], -1)
        ctrl = u[:, None, :].expand(-1, access.num_steps, -1).contiguous()
        res = access.rollout(starts, controls=ctrl)
        states.append(res.states[:, : _SCALE_WINDOW + 1].reshape(-1, n))
        if frac == 0.0:
            finite = res.total_cost[torch.isfinite(res.total_cost)]
            cost_zero = float(finite.mean()) if finite.numel() else 1.0
            span = control_span(access, cost_zero, centre, starts)
    qs = torch.cat(states)
    qs = qs[torch.isfinite(qs).all(1)]
    q_shift, q_scale = qs.mean(0), qs.std(0).clamp_min(1e-6)
    rms_g = access.terminal_cost_grad(qs).detach().pow(2).mean(0).sqrt()
    sub = qs[torch.randperm(qs.shape[0], generator=generator)[:_PROBE_STATES]]
    f_c, f_u = access.control_jacobian_fd(sub)
    fu = f_u.abs().sum(-1).mean(0)
    du = float(span.max())
    zero = centre.expand(sub.shape[0], -1)
    l0 = access.running_cost(sub, zero).detach()
    dl = (access.running_cost(sub, torch.minimum(zero + span, hi)) - l0).abs().mean()
    relevance = torch.where(fu > 1e-12, dl / (fu * du).clamp_min(1e-12), torch.zeros_like(fu))
    # costate = ∂J/∂q: zero-control cost over the state scale, or the control relevance
    p_scale = _floor(torch.maximum(torch.minimum(rms_g, cost_zero / q_scale), relevance))
    policy.set_scales(q_shift, q_scale, p_scale)
    # output scale of the Hamiltonian nets: spread of p·f + l over (rollout q, p ~ N(0, p²))
    p_probe = p_scale * torch.randn(sub.shape[0], n, dtype=sub.dtype, generator=generator)
    h_scale = float(((p_probe * f_c).sum(-1) + l0).std().clamp_min(1e-8))
    spread = _floor(pool.std(0))
    for net in (policy.hamiltonian, policy.decoder_hamiltonian):
        net.h_scale.fill_(h_scale)
        if getattr(net, "skip", None) is not None:
            net.skip_scale.copy_(spread)
        if hasattr(net, "drift_scale"):
            net.drift_scale.copy_(_floor(f_c.std(0)))
            net.input_scale.copy_(_floor(fu))
            net.cost_scale.fill_(float(l0.std().clamp_min(1e-3 * float(l0.abs().mean()) + 1e-8)))
    if policy.input_gain is not None:
        policy.input_gain.set_output_scale(_floor(fu))
    policy.control_span.copy_(span)
    return span

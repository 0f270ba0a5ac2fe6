"""ACoB loss math (paper Section III-B, Eqs. 6-15), as pure jnp functions, and the calibrated
conservative penalty of the ConRFT baseline's offline stage (``cal_ql_penalty``) and the SAC
terms of the HIL-SERL baseline (``tanh_gaussian_log_prob``, ``sac_actor_loss``,
``sac_temperature_loss``; its soft TD target is ``td_target`` on Q - alpha log pi).

Shape letters: K critics, B batch, H chunk (or executed) steps, D action dims,
Dc critic action-representation dims. Every function checks the shapes it is
given (as rlax does) and raises ``ValueError`` naming the offending argument,
so a broadcasting mistake is an error rather than a silently wrong loss.

A *masked mean* is ``sum(mask * x) / max(sum(mask), 1)``: an empty mask gives
exactly 0 (never NaN), and the gradient of an empty-masked loss is 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = [
    "masked_mean",
    "advantage_spread",
    "td_target",
    "td_loss",
    "correction_flags",
    "rank_loss",
    "critic_loss",
    "relative_advantage",
    "relative_loss",
    "behavior_mask",
    "flow_matching_bc_loss",
    "reference_loss",
    "actor_loss",
    "cal_ql_penalty",
    "tanh_gaussian_log_prob",
    "sac_actor_loss",
    "sac_temperature_loss",
]


def _assert_rank(name: str, x, rank: int) -> None:
    if jnp.ndim(x) != rank:
        raise ValueError(f"{name} must have rank {rank}, got shape {jnp.shape(x)}")


def _assert_shape(name: str, x, shape: Sequence[int]) -> None:
    if tuple(jnp.shape(x)) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {jnp.shape(x)}")


def _as_float_mask(name: str, mask, batch: int) -> Array:
    _assert_shape(name, mask, (batch,))
    return jnp.asarray(mask).astype(jnp.float32)


def masked_mean(x: Float[Array, " B"], mask: Float[Array, " B"]) -> Float[Array, ""]:
    """sum(mask * x) / max(sum(mask), 1); 0 for an empty mask."""
    _assert_rank("x", x, 1)
    m = _as_float_mask("mask", mask, x.shape[0])
    # where() keeps a NaN/inf in a masked-out row from poisoning the sum.
    return jnp.sum(jnp.where(m > 0, m * x, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)


def td_target(
    rewards: Float[Array, "B H"],
    done: Float[Array, " B"],
    q_next_target: Float[Array, "K B"],
    gamma: float,
) -> Float[Array, " B"]:
    """Pessimistic chunk TD target, Eq. 6.

        y_t = R_t^(H) + gamma^H (1 - d_t) min_k Q_target_k(omega_{t+1}, a_hat_{t+1}),
        R_t^(H) = sum_{h=0}^{H-1} gamma^h r_{t,h}.

    H is ``rewards.shape[1]`` (the executed primitive steps of the chunk).
    """
    _assert_rank("rewards", rewards, 2)
    b, h = rewards.shape
    _assert_shape("done", done, (b,))
    _assert_rank("q_next_target", q_next_target, 2)
    if q_next_target.shape[1] != b:
        raise ValueError(f"q_next_target must have shape [K, {b}], got {q_next_target.shape}")
    discounts = gamma ** jnp.arange(h, dtype=jnp.float32)
    ret = jnp.sum(rewards * discounts[None, :], axis=1)
    bootstrap = jnp.min(q_next_target, axis=0)
    not_done = 1.0 - jnp.asarray(done).astype(jnp.float32)
    return ret + (gamma**h) * not_done * bootstrap


def td_loss(q: Float[Array, "K B"], y: Float[Array, " B"], mask: Float[Array, " B"]) -> Float[Array, ""]:
    """Ensemble TD loss, Eq. 7: E_B [ (1/K) sum_k (Q_k(omega_t, a_hat_exec) - sg(y_t))^2 ]."""
    _assert_rank("q", q, 2)
    _assert_shape("y", y, (q.shape[1],))
    m = _as_float_mask("mask", mask, q.shape[1])
    # Zero masked-out rows *before* squaring: a NaN/inf there would otherwise give
    # a NaN gradient (0 * NaN) even though the loss value itself is masked.
    keep = m > 0
    q = jnp.where(keep[None, :], q, 0.0)
    y = jnp.where(keep, jax.lax.stop_gradient(y), 0.0)
    err = jnp.mean((q - y[None, :]) ** 2, axis=0)
    return masked_mean(err, m)


def correction_flags(
    a_exec: Float[Array, "B Dc"],
    a_prop: Float[Array, "B Dc"],
    intervened: Float[Array, " B"],
    eps: float,
) -> Float[Array, " B"]:
    """Effective-correction flag c_t (Section III-B, before Eq. 9).

        c_t = 1  iff  i_t = 1  and  ||a_hat_exec - a_hat_prop||_2 > eps_a,

    on critic representations. Returns float32 in {0, 1}.
    """
    _assert_rank("a_exec", a_exec, 2)
    _assert_shape("a_prop", a_prop, a_exec.shape)
    _assert_shape("intervened", intervened, (a_exec.shape[0],))
    dist = jnp.linalg.norm(a_exec - a_prop, axis=-1)
    return jnp.logical_and(jnp.asarray(intervened) > 0, dist > eps).astype(jnp.float32)


def rank_loss(
    adv_exec: Float[Array, "K B"],
    adv_prop: Float[Array, "K B"],
    c: Float[Array, " B"],
    margin: float,
) -> Float[Array, ""]:
    """State-matched local preference ranking, Eq. 9.

    L_rank = E_{c_t=1} [ (1/K) sum_k [m_c - (A_k(omega, a_hat_exec) - A_k(omega, a_hat_prop))]_+^2 ].
    """
    _assert_rank("adv_exec", adv_exec, 2)
    _assert_shape("adv_prop", adv_prop, adv_exec.shape)
    cf = _as_float_mask("c", c, adv_exec.shape[1])
    gap = adv_exec - adv_prop
    per = jnp.mean(jax.nn.relu(margin - gap) ** 2, axis=0)
    return masked_mean(per, cf)


def critic_loss(td: Float[Array, ""], rank: Float[Array, ""], lambda_rank: float = 50.0) -> Float[Array, ""]:
    """ACoB critic objective, Eq. 10: L_critic = L_TD + lambda_rank * L_rank."""
    _assert_rank("td", td, 0)
    _assert_rank("rank", rank, 0)
    return td + lambda_rank * rank


def relative_advantage(
    adv_theta: Float[Array, "K B"],
    adv_ref: Float[Array, "K B"],
    adv_prop: Float[Array, "K B"],
    c: Float[Array, " B"],
) -> Float[Array, " B"]:
    """Pessimistic relative advantage, Eq. 11.

        b_{t,k}  = A_k^ref + c_t [A_k^prop - A_k^ref]_+,
        Delta A_t = min_k [A_k^theta - sg(b_{t,k})].

    The baseline is A_ref without a correction and max(A_ref, A_prop) with one;
    no gradient reaches adv_ref or adv_prop.
    """
    _assert_rank("adv_theta", adv_theta, 2)
    _assert_shape("adv_ref", adv_ref, adv_theta.shape)
    _assert_shape("adv_prop", adv_prop, adv_theta.shape)
    cf = _as_float_mask("c", c, adv_theta.shape[1])
    baseline = adv_ref + cf[None, :] * jax.nn.relu(adv_prop - adv_ref)
    return jnp.min(adv_theta - jax.lax.stop_gradient(baseline), axis=0)


def relative_loss(
    delta_adv: Float[Array, " B"],
    margin: float,
    kappa: float,
    mask: Float[Array, " B"],
) -> Float[Array, ""]:
    """Soft-margin relative-advantage objective, Eq. 12: E[kappa * softplus((m_pi - Delta A_t) / kappa)]."""
    _assert_rank("delta_adv", delta_adv, 1)
    if not kappa > 0:
        raise ValueError(f"kappa must be > 0, got {kappa}")
    per = kappa * jax.nn.softplus((margin - delta_adv) / kappa)
    return masked_mean(per, mask)


def advantage_spread(adv: Float[Array, "K B"], mask: Float[Array, " B"], floor: float = 1e-6) -> Float[Array, ""]:
    """Spread of the critic's advantages over the ensemble and the masked batch,

        s = max(std_{k, t: mask_t = 1} A_k(z_t, a_t), floor),

    the value scale that ``ACoBConfig.rel_scale="advantage_spread"`` reads Eq. 12's m_pi and
    kappa in."""
    _assert_rank("adv", adv, 2)
    m = _as_float_mask("mask", mask, adv.shape[1])
    w = jnp.broadcast_to(m[None, :], adv.shape)
    n = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(adv * w) / n
    var = jnp.sum(w * (adv - mean) ** 2) / n
    return jnp.maximum(jnp.sqrt(var), floor)


def behavior_mask(success: Float[Array, " B"], c: Float[Array, " B"]) -> Float[Array, " B"]:
    """Behavioural mask chi_beh = max(y_suc, c_t) (after Eq. 13)."""
    _assert_rank("success", success, 1)
    _assert_shape("c", c, success.shape)
    return jnp.maximum(jnp.asarray(success).astype(jnp.float32), jnp.asarray(c).astype(jnp.float32))


def flow_matching_bc_loss(
    v_pred: Float[Array, "B H D"],
    noise: Float[Array, "B H D"],
    actions: Float[Array, "B H D"],
    mask: Float[Array, " B"],
) -> Float[Array, ""]:
    """Flow-matching behaviour cloning, Eq. 13.

        l_FM = (1 / (H d_m)) || v(x_eta, z, eta) - u_eta ||_F^2,  u_eta = eps - a_exec,
        L_BC = E[ l_FM | chi_beh = 1 ],

    where the caller forms x_eta = eta * eps + (1 - eta) * a_exec.
    """
    _assert_rank("v_pred", v_pred, 3)
    _assert_shape("noise", noise, v_pred.shape)
    _assert_shape("actions", actions, v_pred.shape)
    _, h, d = v_pred.shape
    target = jax.lax.stop_gradient(noise - actions)
    per = jnp.sum((v_pred - target) ** 2, axis=(1, 2)) / (h * d)
    return masked_mean(per, mask)


def reference_loss(
    a_theta: Float[Array, "B H D"],
    a_ref: Float[Array, "B H D"],
    body_dims,
) -> Float[Array, ""]:
    """Reference regularisation, Eq. 14: E[ (1/(H d_b)) || P_b (a_theta - a_ref) ||_F^2 ].

    ``body_dims`` is a boolean [D] selector (P_b); d_b is its count. The
    reference is a fixed comparator, so no gradient reaches ``a_ref``.
    """
    _assert_rank("a_theta", a_theta, 3)
    _assert_shape("a_ref", a_ref, a_theta.shape)
    _, h, d = a_theta.shape
    _assert_shape("body_dims", body_dims, (d,))
    sel = jnp.asarray(body_dims).astype(a_theta.dtype)
    d_b = jnp.maximum(jnp.sum(sel), 1.0)
    diff = (a_theta - jax.lax.stop_gradient(a_ref)) * sel[None, None, :]
    return jnp.mean(jnp.sum(diff**2, axis=(1, 2)) / (h * d_b))


def actor_loss(
    bc: Float[Array, ""],
    rel: Float[Array, ""],
    ref: Float[Array, ""],
    weights: Sequence[float] = (0.25, 0.5, 0.25),
) -> Float[Array, ""]:
    """Action-expert objective, Eq. 15: w_BC L_BC + w_rel L_rel + w_ref L_ref (weights non-negative)."""
    if len(weights) != 3:
        raise ValueError(f"weights must be (w_bc, w_rel, w_ref), got {weights}")
    if any(w < 0 for w in weights):
        raise ValueError(f"weights must be non-negative, got {weights}")
    w_bc, w_rel, w_ref = weights
    return w_bc * bc + w_rel * rel + w_ref * ref


def cal_ql_penalty(
    q_data: Float[Array, "K B"],
    q_sampled: Float[Array, "M K B"],
    mc_return: Float[Array, " B"],
    mask: Float[Array, " B"],
    temperature: float = 1.0,
    clip_diff: tuple[float, float] = (-float("inf"), float("inf")),
) -> Float[Array, ""]:
    """Calibrated conservative penalty (Cal-QL, Nakamoto et al. 2023), as ConRFT's offline stage
    computes it:

        R = E_{(s,a)~D}[ clip( tau log (1/(M+1)) [ sum_i exp( max(Q(s, a_i), V_mu(s)) / tau )
                                                   + exp( Q(s, a) / tau ) ] - Q(s, a), lo, hi ) ],

    averaged over the K critics, over the M sampled actions a_i of ConRFT's code: uniform in the
    action box, pi's at s and pi's at s', all scored at s. CQL's soft maximum pushes their values
    down and the data's up; with the data action inside the soft maximum too, R >= -tau log(M + 1).
    The calibration max(., V_mu) (V_mu the
    Monte Carlo return of the behaviour policy) stops it from pushing a sampled action's value
    below what the behaviour policy reached from s (ConRFT floors all M, the uniform ones too).
    ``clip_diff`` (lo, hi) bounds each state's difference before the mean (ConRFT's
    cql_clip_diff_min / _max; unbounded by default, as there). tau -> 0 gives the hard maximum.
    """
    _assert_rank("q_data", q_data, 2)
    k, b = q_data.shape
    _assert_rank("q_sampled", q_sampled, 3)
    if q_sampled.shape[1:] != (k, b):
        raise ValueError(f"q_sampled must have shape (M, {k}, {b}), got {q_sampled.shape}")
    _assert_shape("mc_return", mc_return, (b,))
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    lo, hi = float(clip_diff[0]), float(clip_diff[1])
    if not lo < hi:
        raise ValueError(f"clip_diff must be (lo, hi) with lo < hi, got {clip_diff}")
    cal = jnp.maximum(q_sampled, jax.lax.stop_gradient(mc_return)[None, None])
    every = jnp.concatenate([cal, q_data[None]], axis=0)  # [M + 1, K, B]
    soft = temperature * (jax.nn.logsumexp(every / temperature, axis=0) - jnp.log(every.shape[0]))
    return masked_mean(jnp.mean(jnp.clip(soft - q_data, lo, hi), axis=0), mask)


def tanh_gaussian_log_prob(
    mean: Float[Array, "B A"],
    log_std: Float[Array, "B A"],
    pre_tanh: Float[Array, "B A"],
) -> Float[Array, " B"]:
    """log pi(a | s) of a = tanh(u), u ~ N(mean, exp(log_std)^2) (SAC's squashed Gaussian):

        log pi(a) = sum_j [ log N(u_j; mean_j, std_j) - log(1 - tanh(u_j)^2) ],

    with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), exact where tanh saturates.
    """
    _assert_rank("mean", mean, 2)
    _assert_shape("log_std", log_std, mean.shape)
    _assert_shape("pre_tanh", pre_tanh, mean.shape)
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gauss = -0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.sum(gauss - log_det, axis=-1)


def sac_actor_loss(
    q: Float[Array, "K B"],
    log_prob: Float[Array, " B"],
    alpha: Float[Array, ""],
    mask: Float[Array, " B"],
) -> Float[Array, ""]:
    """SAC's policy loss, E_s[ alpha log pi(a|s) - min_k Q_k(s, a) ], a ~ pi reparameterised;
    alpha is held fixed here (``sac_temperature_loss`` moves it)."""
    _assert_rank("q", q, 2)
    _assert_shape("log_prob", log_prob, (q.shape[1],))
    return masked_mean(jax.lax.stop_gradient(alpha) * log_prob - jnp.min(q, axis=0), mask)


def sac_temperature_loss(
    log_alpha: Float[Array, ""],
    log_prob: Float[Array, " B"],
    target_entropy: float,
    mask: Float[Array, " B"],
) -> Float[Array, ""]:
    """SAC's automatic temperature, E_s[ -alpha (log pi(a|s) + H_target) ] in log alpha: alpha
    grows while the policy's entropy -log pi is below the target, and shrinks above it."""
    _assert_rank("log_alpha", log_alpha, 0)
    _assert_rank("log_prob", log_prob, 1)
    gap = jax.lax.stop_gradient(log_prob + target_entropy)
    return masked_mean(-jnp.exp(log_alpha) * gap, mask)

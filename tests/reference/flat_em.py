"""An independent Baum-Welch for the UCI study's flat spec (a test oracle for ``learning.em``).

Written directly on the 4-state chain ``(u, z)`` of one always-active model
over one action: start ``pi_up[u] pi_low[u, z]``, transition ``A_low[u]``
(block-diagonal), emission ``prod_c B_c[z, y_c]`` (missing symbols contribute
1), Dirichlet pseudo-count ``pseudo`` on every free entry. It shares no code
with the engine or ``learning``.
"""

import numpy as np


def flat_map_em(params, batch, n_iter: int = 30, pseudo: float = 0.5):
    """MAP Baum-Welch on the flat spec (module docstring). Returns ``(params, loglik
    trace [n_iter])`` where ``loglik[i]`` is the total log-likelihood under the
    parameters before update ``i`` (a MAP objective with the prior).
    """
    import jax.numpy as jnp
    from hhmm_jax.params import HHMMParams
    out = _em_jit(tuple(jnp.asarray(p, jnp.float64) for p in params[:5]),
                           jnp.asarray(batch.symbols[:, :, 0, :]), jnp.asarray(batch.step_mask),
                           jnp.asarray(batch.model_mask[:, 0]), n_iter, pseudo)
    (pi_up, A_up, pi_low, A_low, em), ll = out
    return HHMMParams(np.asarray(pi_up), np.asarray(A_up), np.asarray(pi_low), np.asarray(A_low),
                      np.asarray(em), np.asarray(params.cause_strength), np.asarray(params.leak)), np.asarray(ll)


def _make_em():
    import functools
    import jax
    import jax.numpy as jnp

    @functools.partial(jax.jit, static_argnames=("n_iter",))
    def run(p, sym, step_mask, plan_mask, n_iter, pseudo):
        B, T, C = sym.shape
        V = p[4].shape[-1]
        onehot = (sym[..., None] == jnp.arange(V)).astype(jnp.float64)      # [B,T,C,V], missing -> 0
        present = (sym >= 0).astype(jnp.float64)
        valid = step_mask & plan_mask[:, None]
        emask = (p[4][0] > 0).astype(jnp.float64)                            # [C,2,V] symbols that exist

        def one(p, _):
            pi_up, A_up, pi_low, A_low, em = p
            # log emission per z: [B,T,2]
            lem = jnp.einsum("btcv,czv->btz", onehot, jnp.log(jnp.where(em[0] > 0, em[0], 1.0)))
            lem = jnp.where(valid[..., None], lem, 0.0)
            le = jnp.concatenate([lem, lem], -1)                              # states (u,z) -> 2u+z
            start = (pi_up[0][:, None] * pi_low[0]).reshape(4)
            trans = jnp.zeros((4, 4)).at[:2, :2].set(A_low[0, 0]).at[2:, 2:].set(A_low[0, 1])

            def fwd(carry, xs):
                a, ll = carry
                le_t, v_t, first = xs
                pred = jnp.where(first[:, None], start[None], a @ trans)
                pred = jnp.where(v_t[:, None], pred, a)
                m = le_t.max(-1, keepdims=True)
                w = pred * jnp.exp(le_t - m)
                s = w.sum(-1)
                a_new = jnp.where(v_t[:, None], w / s[:, None], a)
                ll = ll + jnp.where(v_t, jnp.log(s) + m[:, 0], 0.0)
                return (a_new, ll), (a_new, jnp.where(v_t, s, 1.0), m[:, 0])

            first = (jnp.arange(T) == 0)[:, None] & jnp.ones((T, B), bool)
            xs = (jnp.moveaxis(le, 1, 0), valid.T, first)
            (a_T, ll), (alphas, scales, ms) = jax.lax.scan(fwd, (jnp.full((B, 4), 0.25), jnp.zeros(B)), xs)

            def bwd(beta, xs):
                le_next, v_next, s_next, m_next = xs
                b = (trans @ (jnp.exp(le_next - m_next[:, None]) * beta).T).T / s_next[:, None]
                b = jnp.where(v_next[:, None], b, beta)
                return b, b

            xs_b = (jnp.moveaxis(le, 1, 0)[1:], valid.T[1:], scales[1:], ms[1:])
            _, betas = jax.lax.scan(bwd, jnp.ones((B, 4)), xs_b, reverse=True)
            betas = jnp.concatenate([betas, jnp.ones((1, B, 4))], 0)          # [T,B,4]
            gamma = alphas * betas
            gamma = gamma / jnp.maximum(gamma.sum(-1, keepdims=True), 1e-300)
            gamma = jnp.where(valid.T[..., None], gamma, 0.0)
            # pairwise: xi[t] ∝ alpha_t[i] trans[i,j] e_{t+1}[j] beta_{t+1}[j] / s_{t+1}
            e_next = jnp.exp(jnp.moveaxis(le, 1, 0)[1:] - ms[1:, :, None])
            xi = (alphas[:-1, :, :, None] * trans[None, None] * (e_next * betas[1:])[:, :, None, :]
                  / scales[1:, :, None, None])
            xi = jnp.where(valid.T[1:, :, None, None], xi, 0.0).sum((0, 1))   # [4,4]
            g0 = gamma[0].sum(0)                                               # [4]
            gz = gamma.reshape(T, B, 2, 2).sum(2)                              # [T,B,z]
            e_cnt = jnp.einsum("tbz,btcv->czv", gz, onehot * present[..., None])
            # M-step with Dirichlet pseudo-counts (never on structurally absent symbols)
            nu = g0.reshape(2, 2)
            pi_up_n = (nu.sum(1) + pseudo) / (nu.sum() + 2 * pseudo)
            pi_low_n = (nu + pseudo) / (nu.sum(1, keepdims=True) + 2 * pseudo)
            blocks = jnp.stack([xi[:2, :2], xi[2:, 2:]])
            A_low_n = (blocks + pseudo) / (blocks.sum(-1, keepdims=True) + 2 * pseudo)
            e_n = (e_cnt + pseudo) * emask
            e_n = e_n / e_n.sum(-1, keepdims=True)
            new = (pi_up_n[None], A_up, pi_low_n[None], A_low_n[None], e_n[None])
            return new, jnp.where(plan_mask, ll, 0.0).sum()

        return jax.lax.scan(one, p, None, length=n_iter)

    return run


_em_jit_cache = []


def _em_jit(*args):
    if not _em_jit_cache:
        _em_jit_cache.append(_make_em())
    return _em_jit_cache[0](*args)

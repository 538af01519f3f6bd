"""Compiled kernels of one generation: the population's MSE, DE's and JADE's trials, JADE's
selection. numba compiles them once per machine (cached beside this file).

Why compiled: at the MDB's sizes (populations of tens, STMs of a hundred samples) a
generation written as numpy/torch calls spent most of its time in the ~20 calls' overhead,
not in arithmetic (170 us per DE generation against 25-29 us for the same in C). Each kernel
here is one call. They are pure functions of their arguments: every random number is drawn
by the caller from its ``numpy.random.Generator``, so a seed still fixes the whole search.

The forward pass computes in float32 like the networks' numpy forward (``mdb.genome``), but
tanh is a rational approximation (the 13/6 minimax form used by Eigen for float32, within
3e-7 of ``numpy.tanh``, tested) because it vectorizes where libm's tanh does not; at these
sizes it is most of the arithmetic.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Activation codes, in the order of mdb.evolution.population.ACTIVATIONS.
TANH, SIGMOID, RELU, LINEAR = 0, 1, 2, 3

_CLAMP = np.float32(7.90531110763549805)
_A1, _A3, _A5 = np.float32(4.89352455891786e-03), np.float32(6.37261928875436e-04), np.float32(1.48572235717979e-05)
_A7, _A9 = np.float32(5.12229709037114e-08), np.float32(-8.60467152213735e-11)
_A11, _A13 = np.float32(2.00018790482477e-13), np.float32(-2.76076847742355e-16)
_B0, _B2 = np.float32(4.89352518554385e-03), np.float32(2.26843463243900e-03)
_B4, _B6 = np.float32(1.18534705686654e-04), np.float32(1.19825839466702e-06)
_HALF, _ONE = np.float32(0.5), np.float32(1.0)


@njit(cache=True, inline="always", error_model="numpy", fastmath={"contract"})
def _tanh(x):
    x = min(max(x, -_CLAMP), _CLAMP)
    x2 = x * x
    p = x2 * _A13 + _A11
    p = x2 * p + _A9
    p = x2 * p + _A7
    p = x2 * p + _A5
    p = x2 * p + _A3
    p = x2 * p + _A1
    q = x2 * _B6 + _B4
    q = x2 * q + _B2
    q = x2 * q + _B0
    return x * p / q


@njit(cache=True, error_model="numpy")
def tanh32(x):
    """The kernels' tanh on a float32 array (exposed for its accuracy test)."""
    out = np.empty_like(x)
    for i in range(x.size):
        out.flat[i] = _tanh(x.flat[i])
    return out


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _activate(row, code):
    n = row.shape[0]
    if code == TANH:
        for k in range(n):
            row[k] = _tanh(row[k])
    elif code == SIGMOID:  # sigmoid(x) = (1 + tanh(x / 2)) / 2
        for k in range(n):
            row[k] = _HALF * (_ONE + _tanh(_HALF * row[k]))
    elif code == RELU:
        for k in range(n):
            row[k] = max(row[k], np.float32(0.0))


@njit(cache=True, inline="always", error_model="numpy", fastmath={"contract"})
def _loss(diff, delta):
    """Squared error, or with ``delta > 0`` Huber's: squared up to ``delta``, then linear
    (scaled by 2 so that it equals the squared error where that is below ``delta``)."""
    if delta > 0:
        a = abs(diff)
        if a > delta:
            return delta * (np.float32(2.0) * a - delta)
    return diff * diff


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def mlp_mse(pop, xt, yt, weights, layers, hidden_act, output_act, delta):
    """MSE of every genome of ``pop`` (P, D) on inputs ``xt`` (n_in, N) and targets ``yt``
    (n_out, N), weighted by ``weights`` (N,) summing to 1, or the plain mean when it is
    empty; with ``delta > 0`` (float32) the mean Huber loss instead (see ``_loss``).
    Outputs are averaged first when there are several. A genome whose error is not
    finite gets ``inf``.

    Activations are laid out unit-major, ``(units, N)``, so that every inner loop runs
    over the samples and vectorizes; the sums over samples go to 8 fixed lanes (a fixed
    order, so results do not depend on the machine's vector width)."""
    n_pop = pop.shape[0]
    n = xt.shape[1]
    n_layers = layers.shape[0] - 1
    width = 1
    for i in range(1, layers.shape[0]):
        width = max(width, layers[i])
    a = np.empty((width, n), np.float32)
    b = np.empty((width, n), np.float32)
    sq = np.empty(n, np.float32)
    out = np.empty(n_pop, np.float64)
    weighted = weights.shape[0] == n
    n_out = layers[n_layers]
    for p in range(n_pop):
        g = pop[p]
        pos = 0
        src = xt
        dst = a
        for layer in range(n_layers):
            n_in, units = layers[layer], layers[layer + 1]
            dst = a if layer % 2 == 0 else b
            code = output_act if layer == n_layers - 1 else hidden_act
            for j in range(units):
                row = dst[j]
                bias, w = g[pos + n_in * units + j], g[pos + j]
                s = src[0]
                for k in range(n):
                    row[k] = bias + w * s[k]
                for i in range(1, n_in):
                    w = g[pos + i * units + j]
                    s = src[i]
                    for k in range(n):
                        row[k] += w * s[k]
                _activate(row, code)
            pos += n_in * units + units
            src = dst
        for k in range(n):
            sq[k] = _loss(dst[0, k] - yt[0, k], delta)
        for j in range(1, n_out):
            for k in range(n):
                sq[k] += _loss(dst[j, k] - yt[j, k], delta)
        if weighted:
            for k in range(n):
                sq[k] *= weights[k]
        total = _sum8(sq)
        mse = total / n_out if weighted else total / (n_out * max(n, 1))
        out[p] = mse if np.isfinite(mse) else np.inf
    return out


@njit(cache=True, inline="always", error_model="numpy")
def _sum8(v):
    """Sum in float64 over 8 interleaved lanes, then the lanes in order."""
    lanes = np.zeros(8, np.float64)
    n8 = v.shape[0] - v.shape[0] % 8
    for k in range(0, n8, 8):
        for lane in range(8):
            lanes[lane] += v[k + lane]
    total = 0.0
    for k in range(n8, v.shape[0]):
        total += v[k]
    for lane in range(8):
        total += lanes[lane]
    return total


@njit(cache=True, inline="always", error_model="numpy")
def _others(u, i, n, k, r):
    """Up to three indices in [0, n), distinct and none equal to ``i``, from uniforms
    ``u[0:k]`` (sequential sampling without replacement: the j-th index is drawn from
    the n - 1 - j values left and shifted past those taken, then past ``i``)."""
    for j in range(k):
        r[j] = min(int(u[j] * (n - 1 - j)), n - 2 - j)
    if k >= 2 and r[1] >= r[0]:
        r[1] += 1
    if k == 3:
        lo, hi = min(r[0], r[1]), max(r[0], r[1])
        if r[2] >= lo:
            r[2] += 1
        if r[2] >= hi:
            r[2] += 1
    for j in range(k):
        if r[j] >= i:
            r[j] += 1


@njit(cache=True, nogil=True, error_model="numpy")
def de_trials(x, u, f, cr, bound):
    """DE/rand/1/bin trials of population ``x`` (P, D) from uniforms ``u`` (P, D + 4):
    columns 0..D-1 crossover, D the gene always crossed, D+1..D+3 the three donors."""
    n, d = x.shape
    trials = np.empty_like(x)
    r = np.empty(3, np.int64)
    f32, lo, hi = np.float32(f), np.float32(-bound), np.float32(bound)
    for i in range(n):
        ui = u[i]
        _others(ui[d + 1:], i, n, 3, r)
        jr = min(int(ui[d] * d), d - 1)
        for k in range(d):
            if ui[k] < cr or k == jr:
                v = x[r[0], k] + f32 * (x[r[1], k] - x[r[2], k])
                trials[i, k] = min(max(v, lo), hi)
            else:
                trials[i, k] = x[i, k]
    return trials


@njit(cache=True, nogil=True, error_model="numpy")
def jade_trials(x, fitness, archive, u, mu_f, mu_cr, p_best, bound):
    """JADE's current-to-pbest/1/bin trials with their F and CR, from uniforms ``u``
    (P, D + 10): crossover (D columns), the gene always crossed, r1, r2, r2's repair,
    pbest, F, two for CR, and two keys per member that :func:`jade_tell` thins the archive
    by (returned as a flat copy, row by row).

    F is Cauchy(mu_F, 0.1) conditioned on F > 0 (by its inverse CDF: the distribution
    JADE's regenerate-until-positive gives, in one draw) and capped at 1; CR is
    Normal(mu_CR, 0.1) by Box-Muller on two uniforms, clipped to [0, 1]. Out-of-bound
    genes go halfway back to the parent."""
    n, d = x.shape
    n_arch = archive.shape[0]
    n_union = n + n_arch
    n_best = max(2, int(round(p_best * n)))
    order = np.argsort(fitness, kind="mergesort")
    trials = np.empty_like(x)
    f_out = np.empty(n, np.float64)
    cr_out = np.empty(n, np.float64)
    keys = np.empty(2 * n, np.float32)
    r = np.empty(1, np.int64)
    lo, hi = np.float32(-bound), np.float32(bound)
    f_low = 0.5 + np.arctan(-mu_f / 0.1) / np.pi   # Cauchy CDF at 0
    for i in range(n):
        ui = u[i]
        q = f_low + (1.0 - f_low) * ui[d + 5]
        f = mu_f + 0.1 * np.tan(np.pi * (min(max(q, 1e-7), 1 - 1e-7) - 0.5))
        f = min(max(f, 1e-6), 1.0)
        z = np.sqrt(-2.0 * np.log(max(1.0 - ui[d + 6], 1e-12))) * np.cos(2.0 * np.pi * ui[d + 7])
        cr = min(max(mu_cr + 0.1 * z, 0.0), 1.0)
        f_out[i], cr_out[i] = f, cr
        keys[2 * i], keys[2 * i + 1] = ui[d + 8], ui[d + 9]
        best = order[min(int(ui[d + 4] * n_best), n_best - 1)]
        _others(ui[d + 1:], i, n, 1, r)
        r1 = r[0]
        r2 = min(int(ui[d + 2] * n_union), n_union - 1)
        if r2 == r1 or r2 == i:  # shift past the clash, uniformly over the others
            r2 = (r2 + 1 + min(int(ui[d + 3] * max(n_union - 2, 1)), max(n_union - 2, 1) - 1)) % n_union
        jr = min(int(ui[d] * d), d - 1)
        f32 = np.float32(f)
        for k in range(d):
            xi = x[i, k]
            if ui[k] < cr or k == jr:
                other = x[r2, k] if r2 < n else archive[r2 - n, k]
                v = xi + f32 * (x[best, k] - xi) + f32 * (x[r1, k] - other)
                if v < lo:
                    v = (lo + xi) * np.float32(0.5)
                elif v > hi:
                    v = (hi + xi) * np.float32(0.5)
                trials[i, k] = v
            else:
                trials[i, k] = xi
    return trials, f_out, cr_out, keys


@njit(cache=True, nogil=True, error_model="numpy")
def select(x, fitness, trials, trial_fitness):
    """Greedy selection (a trial no worse than its parent replaces it); returns the new
    population, fitness and which parents were strictly beaten."""
    n, d = x.shape
    pop = np.empty_like(x)
    fit = np.empty_like(fitness)
    strictly = np.empty(n, np.bool_)
    for i in range(n):
        better = trial_fitness[i] <= fitness[i]
        strictly[i] = trial_fitness[i] < fitness[i]
        src = trials[i] if better else x[i]
        for k in range(d):
            pop[i, k] = src[k]
        fit[i] = trial_fitness[i] if better else fitness[i]
    return pop, fit, strictly


@njit(cache=True, nogil=True, error_model="numpy")
def jade_tell(x, fitness, trials, trial_fitness, archive, keys, trial_f, trial_cr, mu_f, mu_cr, c):
    """JADE's selection and adaptation: the new population and fitness, the archive with
    the strictly beaten parents added and thinned back to P members by ``keys`` (random,
    drawn at ask; the first P are kept when there are too few), and mu_F (Lehmer mean of
    the successful F) and mu_CR (their mean CR) moved by rate ``c``."""
    pop, fit, strictly = select(x, fitness, trials, trial_fitness)
    n, d = x.shape
    n_won = 0
    sum_f = sum_f2 = sum_cr = 0.0
    adapt = trial_f.shape[0] == n
    for i in range(n):
        if strictly[i]:
            n_won += 1
        if strictly[i] and adapt:
            sum_f += trial_f[i]
            sum_f2 += trial_f[i] * trial_f[i]
            sum_cr += trial_cr[i]
    # The archive and the beaten parents, in that order, thinned to P members: the P of
    # smallest key (ties by position) when there are more, written straight into the result
    # without building their union first.
    n_arch = archive.shape[0]
    m = n_arch + n_won
    keep = np.ones(m, np.bool_)
    if m > n:
        if keys.shape[0] >= m:
            keep[:] = False
            idx = np.argsort(keys[:m], kind="mergesort")
            for t in range(n):
                keep[idx[t]] = True
        else:
            keep[n:] = False
    union = np.empty((min(m, n), d), np.float32)
    row = 0
    for j in range(n_arch):
        if keep[j]:
            union[row] = archive[j]
            row += 1
    j = n_arch
    for i in range(n):
        if strictly[i]:
            if keep[j]:
                union[row] = x[i]
                row += 1
            j += 1
    if n_won > 0 and adapt:
        mu_cr = (1 - c) * mu_cr + c * sum_cr / n_won
        mu_f = (1 - c) * mu_f + c * sum_f2 / sum_f
    return pop, fit, union, mu_f, mu_cr


def warm() -> None:
    """Compile (or load from the cache) every kernel with the argument types the engine
    uses. The first compilation on a machine takes some 10 s: the launcher and the set-up
    do it once, so that evolvers started together do not each compile."""
    x = np.zeros((4, 3), np.float32)
    fitness = np.zeros(4, np.float64)
    u = np.zeros((4, 3 + 10), np.float32)
    mlp_mse(x, np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32), np.zeros(0, np.float32),
            np.array([1, 1], np.int64), TANH, LINEAR, np.float32(0.0))
    de_trials(x, u, 0.5, 0.9, 5.0)
    _, f, cr, _ = jade_trials(x, fitness, np.zeros((0, 3), np.float32), u, 0.5, 0.5, 0.1, 5.0)
    jade_tell(x, fitness, x, fitness, np.zeros((0, 3), np.float32), np.zeros(8, np.float32), f, cr, 0.5, 0.5, 0.1)
    tanh32(np.zeros(2, np.float32))


if __name__ == "__main__":
    warm()

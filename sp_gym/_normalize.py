"""One compiled call for a training step of SB3's ``VecNormalize``, with SB3's numbers bit for bit.

:class:`sp_gym.sb3.LeanVecNormalize` steps with :func:`normalize_step` where it applies (Box
observations of float32, training on, observations and rewards normalised). On a batch of a few
envs, SB3's ``VecNormalize.step_wait`` is about sixty numpy calls on arrays of a few numbers,
whose cost is numpy's per call, not the arithmetic. This kernel does the same floating-point
operations in the same order:

* ``RunningMeanStd.update`` of the observations: ``np.mean`` / ``np.var`` over the batch in
  float32 (rows summed in order, the division by the count in float64 and rounded to float32, as
  numpy's ``true_divide`` by an ``intp`` does), then ``update_from_moments`` in float64 but for
  ``batch_var * batch_count``, which numpy computes in float32 (a Python int times a float32
  array);
* the normalised observations ``clip((obs - mean) / sqrt(var + epsilon))`` as float32;
* the discounted returns ``returns * gamma + rewards`` and their ``RunningMeanStd`` (a 1-d sum,
  which numpy adds pairwise: :func:`pairwise_sum` is numpy's algorithm);
* the normalised rewards ``clip(rewards / sqrt(ret_var + epsilon))`` in float64, as float32;
* ``returns[dones] = 0``.

``tests/test_sb3.py`` compares it with SB3's ``VecNormalize`` over long runs, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from sp_gym._jit import njit

__all__ = ["normalize_step", "pairwise_sum"]


@njit
def pairwise_sum(a):  # pragma: no cover - compiled
    """``np.add.reduce`` of a contiguous 1-d float64 array: numpy's pairwise summation (blocks
    of up to 128 summed with eight partial sums, halved recursively above)."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[0], a[1], a[2], a[3]
        r4, r5, r6, r7 = a[4], a[5], a[6], a[7]
        i = 8
        while i < n - (n % 8):
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(a[:n2]) + pairwise_sum(a[n2:])


@njit
def _update_moments(mean, var, count, batch_mean, batch_var, batch_count, new_mean, new_var,
                    var32):  # pragma: no cover - compiled
    """``RunningMeanStd.update_from_moments`` per component (float64); returns the new count.

    ``var32``: the batch variance is float32 (observations), and numpy computes
    ``batch_var * batch_count`` (a Python int) in float32."""
    tot_count = count + batch_count
    for j in range(mean.shape[0]):
        delta = batch_mean[j] - mean[j]
        new_mean[j] = mean[j] + delta * batch_count / tot_count
        m_a = var[j] * count
        if var32:
            m_b = np.float64(np.float32(batch_var[j]) * np.float32(batch_count))
        else:
            m_b = batch_var[j] * batch_count
        m_2 = m_a + m_b + delta * delta * count * batch_count / (count + batch_count)
        new_var[j] = m_2 / (count + batch_count)
    return batch_count + count


@njit
def normalize_step(obs, rewards, dones, obs_mean, obs_var, ret_mean, ret_var, counts, returns,
                   gamma, epsilon, clip_obs, clip_reward, work, obs_out, rew_out,
                   new_obs_mean, new_obs_var, new_ret_mean, new_ret_var):  # pragma: no cover
    """A training step of ``VecNormalize`` (see the module docstring).

    ``obs`` ``(n, d)`` float32, ``rewards`` ``(n,)`` float32, ``dones`` ``(n,)`` bool; the
    statistics ``obs_mean``/``obs_var`` ``(d,)``, ``ret_mean``/``ret_var`` ``(1,)`` and
    ``counts = [obs count, ret count]`` (updated in place); ``returns`` ``(n,)`` (updated in
    place); ``work`` ``(2 d + n,)`` scratch. Writes ``obs_out`` ``(n, d)`` float32, ``rew_out``
    ``(n,)`` float32 and the new statistics ``new_*``.
    """
    n, d = obs.shape
    nf = np.float64(n)
    # np.mean / np.var of the float32 batch (rows in order; / count in float64, to float32)
    bmean32 = work[:d]
    bvar32 = work[d:2 * d]
    for j in range(d):
        s = np.float32(0.0)
        for i in range(n):
            s += obs[i, j]
        bmean32[j] = np.float32(np.float64(s) / nf)
    for j in range(d):
        m = np.float32(bmean32[j])
        s = np.float32(0.0)
        for i in range(n):
            x = obs[i, j] - m
            s += x * x
        bvar32[j] = np.float32(np.float64(s) / nf)
    counts[0] = _update_moments(obs_mean, obs_var, counts[0], bmean32, bvar32, nf,
                                new_obs_mean, new_obs_var, True)
    for j in range(d):
        scale = math.sqrt(new_obs_var[j] + epsilon)
        mu = new_obs_mean[j]
        for i in range(n):
            v = (np.float64(obs[i, j]) - mu) / scale
            if v < -clip_obs:
                v = -clip_obs
            elif v > clip_obs:
                v = clip_obs
            obs_out[i, j] = np.float32(v)
    # the discounted returns and their statistics (float64; a 1-d sum: pairwise)
    ret = work[2 * d:2 * d + n]
    for i in range(n):
        returns[i] = returns[i] * gamma + np.float64(rewards[i])
    rmean = pairwise_sum(returns) / nf
    for i in range(n):
        x = returns[i] - rmean
        ret[i] = x * x
    rvar = pairwise_sum(ret) / nf
    bm = work[:1]
    bv = work[1:2]
    bm[0] = rmean
    bv[0] = rvar
    counts[1] = _update_moments(ret_mean, ret_var, counts[1], bm, bv, nf, new_ret_mean,
                                new_ret_var, False)
    scale = math.sqrt(new_ret_var[0] + epsilon)
    for i in range(n):
        v = np.float64(rewards[i]) / scale
        if v < -clip_reward:
            v = -clip_reward
        elif v > clip_reward:
            v = clip_reward
        rew_out[i] = np.float32(v)
        if dones[i]:
            returns[i] = 0.0

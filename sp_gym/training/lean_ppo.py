"""PPO with a leaner rollout: the same training, bit for bit, with less torch per env step.

SB3's ``collect_rollouts`` calls the policy once per vector step, and on a batch of a few
observations that call is mostly per-call overhead, not arithmetic: ``ActorCriticPolicy.forward``
goes through eight ``nn.Module`` calls, builds a ``torch.distributions.Normal`` (validating its
arguments), samples from it and validates the sample again for ``log_prob``. ``sp-gym train``'s
rollouts step the compiled batch, so at 4 envs this call was as expensive as the env step itself
(about 400 of 1640 us per vector step here, ``benchmarks/results.md``, 2026-12-24).

:class:`LeanPPO` is SB3's ``PPO`` with :meth:`LeanPPO.collect_rollouts` computing that call with
the same tensor operations, in the same order, on the same parameters and with the same draws
from torch's generator, without the module and distribution machinery (:func:`rollout_step`):
the networks in torch, the Gaussian's sampling arithmetic and log-probability after them in
numpy on the same float32 values (:class:`RolloutStep`). The actions, values and
log-probabilities are the same bits, so a run is the same run (``tests/test_lean_ppo.py``
trains both and compares every parameter). Anything it does not
cover (another policy class or distribution, gSDE, custom feature extractors or layers) takes
SB3's own ``collect_rollouts``. The model is a ``PPO`` in every other respect: ``save`` writes
the same zip, which ``PPO.load`` reads (the zip does not record the algorithm's class).

The rollout loop itself is stable-baselines3's (``OnPolicyAlgorithm.collect_rollouts`` of SB3
2.9, MIT licence), with the policy call replaced, ``np.clip`` of the actions as its two ufuncs
and the rollout buffer's entries written without ``RolloutBuffer.add``'s intermediate copies
(the same values).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["LeanPPO", "RolloutStep", "rollout_step"]

#: ``math.log(math.sqrt(2 * math.pi))``, the constant of ``torch.distributions.Normal.log_prob``
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))

#: Activation modules and the function their ``forward`` calls (the same kernel, no module call).
_ACTIVATIONS: dict[type, Callable[[th.Tensor], th.Tensor]] = {
    th.nn.Tanh: th.tanh,
    th.nn.ReLU: F.relu,
    th.nn.Sigmoid: th.sigmoid,
    th.nn.ELU: F.elu,
    th.nn.GELU: F.gelu,
    th.nn.SiLU: F.silu,
    th.nn.LeakyReLU: F.leaky_relu,
}

Layer = tuple[Any, ...]


def _plain_layers(net: th.nn.Module) -> list[Layer] | None:
    """``net`` (an ``nn.Sequential``) as ``("linear", module)`` / ``("act", fn)`` steps, or
    ``None`` if a layer is anything else or an activation has non-default arguments (hooks:
    :func:`rollout_step` refuses any module of the policy that has one)."""
    if type(net) is not th.nn.Sequential:
        return None
    layers: list[Layer] = []
    for layer in net:
        if type(layer) is th.nn.Linear:
            layers.append(("linear", layer))
        elif type(layer) in _ACTIVATIONS and _default_activation(layer):
            layers.append(("act", _ACTIVATIONS[type(layer)]))
        else:
            return None
    return layers


def _default_activation(layer: th.nn.Module) -> bool:
    """Whether ``layer``'s ``forward`` is its function at the default arguments."""
    if isinstance(layer, (th.nn.ReLU, th.nn.SiLU)):
        return not layer.inplace
    if isinstance(layer, th.nn.ELU):
        return layer.alpha == 1.0 and not layer.inplace
    if isinstance(layer, th.nn.LeakyReLU):
        return layer.negative_slope == 0.01 and not layer.inplace
    if isinstance(layer, th.nn.GELU):
        return layer.approximate == "none"
    return True


def _run(layers: list[Layer], x: th.Tensor) -> th.Tensor:
    for kind, op in layers:
        x = F.linear(x, op.weight, op.bias) if kind == "linear" else op(x)
    return x


def rollout_step(policy: Any) -> RolloutStep | None:
    """``policy(obs)`` (``ActorCriticPolicy.forward``: sampled actions, values, log-probability)
    without SB3's module and distribution machinery, or ``None`` where it does not apply.

    It applies to an ``ActorCriticPolicy`` (SB3's own class, e.g. PPO's ``MlpPolicy``) with a
    diagonal Gaussian (Box actions, no gSDE, no squashing), Box observations (not images) through
    ``FlattenExtractor``, an ``MlpExtractor`` of ``Linear`` layers and plain activations and
    ``Linear`` action and value heads, none of them with hooks, on the CPU. It computes::

        features = obs.float().flatten(1)
        latent_pi, latent_vf = policy_net(features), value_net(features)
        values = value_head(latent_vf);  mean = action_net(latent_pi)
        std = ones_like(mean) * log_std.exp()
        actions = mean + normal_like(mean) * std                  # Normal.rsample
        log_prob = (-(actions - mean)**2 / (2 * std**2) - std.log() - log(sqrt(2 pi))).sum(1)

    with the operations, their order and the generator draw of SB3 and torch (SB3 2.9,
    torch 2.x), so the results are the same bits (the actions as a numpy array, see
    :class:`RolloutStep`). Call it under ``torch.no_grad()``.
    """
    ok = (type(policy) is ActorCriticPolicy
          and policy.device.type == "cpu"  # (the Gaussian's arithmetic runs in numpy)
          and type(policy.action_dist) is DiagGaussianDistribution
          and not policy.use_sde and not policy.squash_output
          and isinstance(policy.observation_space, spaces.Box)
          and isinstance(policy.action_space, spaces.Box)
          and not is_image_space(policy.observation_space)  # (no /255 nor CNN here)
          and type(policy.mlp_extractor) is MlpExtractor
          and type(policy.action_net) is th.nn.Linear and type(policy.value_net) is th.nn.Linear
          and all(type(e) is FlattenExtractor for e in (policy.pi_features_extractor,
                                                        policy.vf_features_extractor))
          and not any(m._forward_hooks or m._forward_pre_hooks for m in policy.modules()))
    if not ok:
        return None
    pi = _plain_layers(policy.mlp_extractor.policy_net)
    vf = _plain_layers(policy.mlp_extractor.value_net)
    if pi is None or vf is None:
        return None
    return RolloutStep(policy, pi, vf)


class RolloutStep:
    """The policy call of :func:`rollout_step` (build it with that function, once per rollout:
    it keeps the Gaussian's scale terms of the policy's ``log_std`` at that time).

    The networks run in torch (their matrix products and activations are torch's kernels);
    the Gaussian's sampling arithmetic and ``log_prob`` after them run in numpy on the same
    float32 values: each is an elementwise IEEE operation (``+``, ``-``, ``*``, ``/``, the
    square as ``x * x`` in both libraries, the constant rounded to float32 in both), so the
    results are the same bits, without a torch dispatch per operation (about 60 us of a
    4-observation call). ``log_prob``'s sum over action dimensions is numpy's for up to two
    dimensions (one addition) and torch's beyond, where the two libraries' summation orders
    may differ.
    """

    def __init__(self, policy: ActorCriticPolicy, pi: list[Layer], vf: list[Layer]) -> None:
        self.policy, self._pi, self._vf = policy, pi, vf
        self._action_shape = (-1, *policy.action_space.shape)  # type: ignore[misc]
        self._last_mean: th.Tensor | None = None
        # the Gaussian's scale terms, which depend only on log_std (fixed during a rollout)
        # and the batch shape: the same values SB3 recomputes at every call, and whether
        # numpy may take the arithmetic (see _scale_terms)
        self._scale: tuple[th.Tensor, np.ndarray, np.ndarray, np.ndarray, float] | None = None

    def _scale_terms(self, mean: th.Tensor
                     ) -> tuple[th.Tensor, np.ndarray, np.ndarray, np.ndarray, float]:
        """``(std, std, 2 * std**2, std.log(), bound)`` for a batch shaped like ``mean``
        (computed by torch, as ``Normal`` does; the first as a tensor, the next three as
        float32 arrays). ``bound``: the largest ``|mean|`` for which the numpy arithmetic
        cannot overflow, nor divide by zero, where torch's would be silent: with every std in
        ``[1e-10, 1e10]`` (``log_std`` within +-23) and ``|mean| <= 1e18 min(std)`` the
        squared deviation over ``2 std**2`` stays below about 1e38 (a float32 normal draw is
        below 9 in magnitude); else -1 (every call takes torch's arithmetic)."""
        if self._scale is None or self._scale[0].shape != mean.shape:
            std = th.ones_like(mean) * self.policy.log_std.exp()
            lo, hi = float(std.min()), float(std.max())
            bound = min(1e18 * lo, 1e25) if 1e-10 <= lo and hi <= 1e10 else -1.0
            self._scale = (std, std.numpy(), (2 * std ** 2).numpy(), std.log().numpy(), bound)
        return self._scale

    def __call__(self, obs: th.Tensor) -> tuple[np.ndarray, th.Tensor, th.Tensor]:
        """``(actions, values, log_prob)`` of ``policy(obs)``: the actions as a numpy array
        (what SB3's loop makes of them at once), the others as tensors."""
        if th.is_grad_enabled():
            raise RuntimeError("RolloutStep: call it under torch.no_grad() (it computes the "
                               "policy's rollout call, which SB3 makes without gradients)")
        policy = self.policy
        features = obs.float().flatten(1)  # preprocess_obs (Box) + FlattenExtractor
        latent_pi, latent_vf = _run(self._pi, features), _run(self._vf, features)
        values = F.linear(latent_vf, policy.value_net.weight, policy.value_net.bias)
        mean_t = F.linear(latent_pi, policy.action_net.weight, policy.action_net.bias)
        std_t, std, two_var, log_std, bound = self._scale_terms(mean_t)
        noise = th.empty(mean_t.shape, dtype=mean_t.dtype, device=mean_t.device).normal_()
        self._last_mean = mean_t
        mean = mean_t.numpy()
        # (NaN and inf fail the test too: a diverged policy takes torch's path, which raises
        # SB3's ValueError on a NaN mean)
        if not float(np.abs(mean).max()) <= bound:
            return self._torch_tail(mean_t, std_t, noise, values)
        actions = mean + noise.numpy() * std  # Normal.rsample
        log_prob = -((actions - mean) ** 2) / two_var - log_std - _LOG_SQRT_2PI
        if log_prob.shape[1] == 1:
            summed = th.from_numpy(log_prob[:, 0].copy())
        elif log_prob.shape[1] == 2:
            summed = th.from_numpy(log_prob[:, 0] + log_prob[:, 1])
        else:
            summed = th.from_numpy(log_prob).sum(dim=1)
        return actions.reshape(self._action_shape), values, summed

    def _torch_tail(self, mean: th.Tensor, std: th.Tensor, noise: th.Tensor,
                    values: th.Tensor) -> tuple[np.ndarray, th.Tensor, th.Tensor]:
        """The Gaussian's part of the call as SB3 computes it, through torch's ``Normal``
        (whose argument check raises SB3's ``ValueError`` on a NaN mean or a zero scale),
        on the noise already drawn: for a non-finite mean or an extreme ``log_std``."""
        dist = th.distributions.Normal(mean, std)
        actions = dist.loc + noise * dist.scale  # Normal.rsample
        log_prob = dist.log_prob(actions).sum(dim=1)
        return actions.numpy().reshape(self._action_shape), values, log_prob

    def settle(self) -> None:
        """Leave ``policy.action_dist`` as SB3's forward would after the last call: holding
        that call's ``Normal`` (under ``torch.no_grad()``)."""
        if self._last_mean is not None:
            self.policy.action_dist.proba_distribution(  # type: ignore[call-arg]
                self._last_mean, self.policy.log_std)


def _add(buffer: RolloutBuffer, obs: Any, action: np.ndarray, reward: np.ndarray,
         episode_start: Any, value: th.Tensor, log_prob: th.Tensor) -> None:
    """``buffer.add(...)``: for SB3's own ``RolloutBuffer`` the same entries written without
    its intermediate copies (``np.array`` of each argument, ``clone`` of the tensors: the
    assignments copy anyway); any other buffer class through its own ``add``."""
    if type(buffer) is not RolloutBuffer or not isinstance(obs, np.ndarray):
        buffer.add(obs, action, reward, episode_start, value, log_prob)
        return
    pos = buffer.pos
    buffer.observations[pos] = obs
    buffer.actions[pos] = action.reshape((buffer.n_envs, buffer.action_dim))
    buffer.rewards[pos] = reward
    buffer.episode_starts[pos] = episode_start
    buffer.values[pos] = value.cpu().numpy().flatten()
    buffer.log_probs[pos] = log_prob.cpu().numpy()
    buffer.pos += 1
    if buffer.pos == buffer.buffer_size:
        buffer.full = True


class LeanPPO(PPO):
    """SB3's ``PPO``, with its rollouts' policy calls through :func:`rollout_step`: the same
    run bit for bit, faster per env step (see the module docstring). A drop-in for ``PPO``
    (the same arguments; ``LeanPPO.load`` reads any PPO zip and ``PPO.load`` reads its)."""

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback,
                         rollout_buffer: RolloutBuffer, n_rollout_steps: int) -> bool:
        step = rollout_step(self.policy)
        if step is None:  # anything rollout_step does not cover: SB3's own loop
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        # the loop of OnPolicyAlgorithm.collect_rollouts (SB3 2.9) without gSDE (rollout_step
        # refuses it), discrete actions and squashing, with self.policy(obs_tensor) -> step
        self.policy.set_training_mode(False)
        # SB3's forward replaces action_dist.distribution at every step; this loop does not
        # build one, so that of the last training minibatch (tensors of an autograd graph,
        # which deepcopy refuses) is dropped here and the last step's is set at the end
        self.policy.action_dist.distribution = None
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        box: Any = self.action_space  # a Box (rollout_step checked)
        low, high = box.low, box.high
        while n_steps < n_rollout_steps:
            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                actions, values, log_probs = step(obs_tensor)  # type: ignore[arg-type]
            # np.clip (the Gaussian is unbounded) as its two ufuncs: the same values, NaN
            # included, without np.clip's Python-level dispatch
            clipped_actions = np.minimum(np.maximum(actions, low), high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            # callbacks see the loop's variables under SB3's names
            callback.update_locals(locals())
            if not callback.on_step():
                with th.no_grad():
                    step.settle()
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            # timeouts: bootstrap with the value function (SB3 issue #633)
            for idx, done in enumerate(dones):
                if (done and infos[idx].get("terminal_observation") is not None
                        and infos[idx].get("TimeLimit.truncated", False)):
                    terminal_obs = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                    with th.no_grad():
                        terminal_value = self.policy.predict_values(
                            terminal_obs)[0]  # type: ignore[arg-type]
                    rewards[idx] += self.gamma * terminal_value
            _add(rollout_buffer, self._last_obs, actions, rewards, self._last_episode_starts,
                 values, log_probs)
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        with th.no_grad():  # the value of the last step
            step.settle()
            values = self.policy.predict_values(
                obs_as_tensor(new_obs, self.device))  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

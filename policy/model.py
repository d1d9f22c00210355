"""The learned dynamics model: frames, the model around a modular core, its loss.

Frames (per module type, from the catalog; nothing branches on type names):

- model input: a floating base drops x, y and yaw and expresses its linear
  and angular velocity in the yaw-aligned frame (rotated by -yaw); a limb
  keeps its state; the module's actions follow;
- prediction: the state delta in that frame (full state width): the base's
  x, y displacement and velocity changes rotated by -yaw of the current
  state, angle deltas wrapped to [-pi, pi);
- :func:`integrate` applies a delta back to a world-frame state (angles
  wrapped), :func:`state_delta` is its inverse.

Everything is written with out-of-place torch ops so that
:meth:`DynamicsModel.step` works under ``torch.func`` (jacfwd, vmap).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from modules_hw.catalog import BASE_STATE_FIELDS, Catalog, ModuleType
from policy.gnn import gaussian_nll
from policy.graph import GraphBatch
from policy.layouts import model_in_dims, model_out_dims

__all__ = [
    "wrap_angle",
    "model_state",
    "state_delta",
    "integrate",
    "DynamicsModel",
    "TypeStates",
    "normalisation_stats",
]

TypeStates = dict[str, Tensor]
"""Per module type: a tensor [..., n_t, dim]."""

_B = {name: i for i, name in enumerate(BASE_STATE_FIELDS)}
_KEEP = [_B["z"], _B["roll"], _B["pitch"]]


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _rot(v: Tensor, c: Tensor, s: Tensor) -> Tensor:
    """Rotate the x, y part of [..., 3] vectors by the angle with cos c, sin s."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y, v[..., 2]], dim=-1)


_MASKS: dict[tuple[tuple[bool, ...], str], Tensor] = {}


def _angle_mask(mtype: ModuleType, like: Tensor) -> Tensor:
    key = (mtype.angle_mask, str(like.device))
    if key not in _MASKS:
        _MASKS[key] = torch.tensor(mtype.angle_mask, dtype=torch.bool, device=like.device)
    return _MASKS[key]


def model_state(mtype: ModuleType, state: Tensor) -> Tensor:
    """World-frame module state [..., S] -> its model-frame part of the input."""
    if not mtype.floating_base:
        return state
    yaw = state[..., _B["yaw"]]
    c, s = torch.cos(yaw), torch.sin(yaw)
    v = _rot(state[..., 6:9], c, -s)
    w = _rot(state[..., 9:12], c, -s)
    return torch.cat([state[..., _KEEP], v, w], dim=-1)


def state_delta(mtype: ModuleType, s0: Tensor, s1: Tensor) -> Tensor:
    """The model-frame delta that takes world state ``s0`` to ``s1`` (inverse of :func:`integrate`)."""
    mask = _angle_mask(mtype, s0)
    d = torch.where(mask, wrap_angle(s1 - s0), s1 - s0)
    if not mtype.floating_base:
        return d
    yaw = s0[..., _B["yaw"]]
    c, s = torch.cos(yaw), torch.sin(yaw)
    pos = _rot(d[..., 0:3], c, -s)
    return torch.cat([pos, d[..., 3:6], _rot(d[..., 6:9], c, -s), _rot(d[..., 9:12], c, -s)], dim=-1)


def integrate(mtype: ModuleType, s0: Tensor, delta: Tensor) -> Tensor:
    """Apply a model-frame delta to world state ``s0`` (angles wrapped)."""
    if mtype.floating_base:
        yaw = s0[..., _B["yaw"]]
        c, s = torch.cos(yaw), torch.sin(yaw)
        delta = torch.cat(
            [_rot(delta[..., 0:3], c, s), delta[..., 3:6], _rot(delta[..., 6:9], c, s), _rot(delta[..., 9:12], c, s)],
            dim=-1,
        )
    s1 = s0 + delta
    return torch.where(_angle_mask(mtype, s0), wrap_angle(s1), s1)


class DynamicsModel(nn.Module):
    """A modular core (GNN or an MLP baseline with the same forward API) as a dynamics model.

    The core maps per-type model inputs to per-type Gaussian deltas. With
    normalisation on, inputs and output deltas are standardised with
    statistics from the training data (:meth:`set_normalisation`); the
    per-dimension delta scale is always stored, as the unit of the
    validation error.
    """

    def __init__(self, catalog: Catalog, core: nn.Module, normalise: bool = True) -> None:
        super().__init__()
        self.catalog = catalog
        self.core = core
        self.normalise = normalise
        self.in_dims = model_in_dims(catalog)
        self.out_dims = model_out_dims(catalog)
        self.state_dims = {t.name: t.state_dim for t in catalog.types}
        self.action_dims = {t.name: t.action_dim for t in catalog.types}
        for t in catalog.names:
            self.register_buffer(f"in_mean_{t}", torch.zeros(self.in_dims[t]))
            self.register_buffer(f"in_std_{t}", torch.ones(self.in_dims[t]))
            self.register_buffer(f"out_mean_{t}", torch.zeros(self.out_dims[t]))
            self.register_buffer(f"out_std_{t}", torch.ones(self.out_dims[t]))
            self.register_buffer(f"err_scale_{t}", torch.ones(self.out_dims[t]))

    def _buf(self, kind: str, t: str) -> Tensor:
        b = self.get_buffer(f"{kind}_{t}")
        return b

    def set_normalisation(self, stats: Mapping[str, Mapping[str, Tensor]]) -> None:
        """stats[type] holds in_mean, in_std, out_mean, out_std (per dim); std floored at 1e-6."""
        for t, st in stats.items():
            self._buf("err_scale", t).copy_(st["out_std"].clamp_min(1e-6))
            if self.normalise:
                self._buf("in_mean", t).copy_(st["in_mean"])
                self._buf("in_std", t).copy_(st["in_std"].clamp_min(1e-6))
                self._buf("out_mean", t).copy_(st["out_mean"])
                self._buf("out_std", t).copy_(st["out_std"].clamp_min(1e-6))

    # -- one step -------------------------------------------------------------

    def inputs(self, states: Mapping[str, Tensor], actions: Mapping[str, Tensor]) -> TypeStates:
        """Normalised core inputs from world-frame states and actions."""
        out = {}
        for mt in self.catalog.types:
            x = torch.cat([model_state(mt, states[mt.name]), actions[mt.name]], dim=-1)
            out[mt.name] = (x - self._buf("in_mean", mt.name)) / self._buf("in_std", mt.name)
        return out

    def predict(self, graph: GraphBatch, states: Mapping[str, Tensor], actions: Mapping[str, Tensor]
                ) -> dict[str, tuple[Tensor, Tensor]]:
        """Per type (mean, log-variance) of the normalised model-frame delta."""
        return self.core(graph, self.inputs(states, actions))  # type: ignore[no-any-return]

    def denormalise(self, t: str, delta: Tensor) -> Tensor:
        return delta * self._buf("out_std", t) + self._buf("out_mean", t)

    def step_types(self, graph: GraphBatch, states: Mapping[str, Tensor], actions: Mapping[str, Tensor]
                   ) -> TypeStates:
        """Next world-frame states (the mean prediction), per type."""
        pred = self.predict(graph, states, actions)
        return {mt.name: integrate(mt, states[mt.name], self.denormalise(mt.name, pred[mt.name][0]))
                for mt in self.catalog.types}

    def step(self, graph: GraphBatch, states_flat: Tensor | Sequence[Tensor],
             actions_flat: Tensor | Sequence[Tensor]) -> Tensor | list[Tensor]:
        """Next world-frame states from per-design flat states and actions (design order).

        ``states_flat`` is one tensor [N, S] when the graph holds one design
        group, else one per group; the result has the same structure. Pure
        torch, differentiable, usable under ``torch.func`` transforms.
        """
        single = isinstance(states_flat, Tensor)
        s_list = [states_flat] if isinstance(states_flat, Tensor) else list(states_flat)
        a_list = [actions_flat] if isinstance(actions_flat, Tensor) else list(actions_flat)
        states = graph.pack(s_list, self.state_dims)
        actions = graph.pack(a_list, self.action_dims)
        nxt = graph.unpack(self.step_types(graph, states, actions), self.state_dims)
        return nxt[0] if single else nxt

    # -- multi-step loss and error --------------------------------------------

    def loss(self, graph: GraphBatch, states: Mapping[str, Tensor], actions: Mapping[str, Tensor],
             discount: float = 0.95, nll_beta: float = 0.0) -> Tensor:
        """Multi-step Gaussian NLL over recursively predicted states.

        ``states[t]`` is [H+1, n_t, S_t] (true states), ``actions[t]`` [H, n_t, A_t].
        Step k's target is the delta from the *predicted* state to the true
        next state; the prediction's mean is integrated for the next step.

        ``nll_beta`` > 0 weights each term by its predicted variance to the
        power beta, held constant in the gradient (beta-NLL, Seitzer et al.
        2022): with plain NLL (0, the paper's) a dimension the model cannot
        yet predict gets a large variance, which divides its mean's gradient
        by that variance and can stall it there for good; beta 1 gives every
        mean the gradient of a squared error.
        """
        horizon = next(iter(actions.values())).shape[0]
        s_hat = {t: states[t][0] for t in self.catalog.names}
        total = states[self.catalog.names[0]].new_zeros(())
        weight = 0.0
        for k in range(horizon):
            pred = self.predict(graph, s_hat, {t: actions[t][k] for t in self.catalog.names})
            nll, count = total.new_zeros(()), 0
            nxt = {}
            for mt in self.catalog.types:
                t = mt.name
                mu, logvar = pred[t]
                target = (state_delta(mt, s_hat[t], states[t][k + 1]) - self._buf("out_mean", t)) / self._buf(
                    "out_std", t)
                nll = nll + gaussian_nll(mu, logvar, target, nll_beta).sum()
                count += mu.numel()
                nxt[t] = integrate(mt, s_hat[t], self.denormalise(t, mu))
            total = total + discount**k * nll / max(count, 1)
            weight += discount**k
            s_hat = nxt
        return total / weight

    @torch.no_grad()
    def multistep_error(self, graph: GraphBatch, states: Mapping[str, Tensor], actions: Mapping[str, Tensor],
                        scale: Mapping[str, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Mean squared error per predicted step [H] in units of the one-step delta std.

        ``scale`` (per type, per dim) defaults to the training data's delta
        std stored in the model. Returns (model error, constant-baseline
        error); the baseline predicts no change from the first state.
        """
        horizon = next(iter(actions.values())).shape[0]
        s_hat = {t: states[t][0] for t in self.catalog.names}
        model_err, base_err = [], []
        for k in range(horizon):
            s_hat = self.step_types(graph, s_hat, {t: actions[t][k] for t in self.catalog.names})
            m, b = [], []
            for mt in self.catalog.types:
                unit = self._buf("err_scale", mt.name) if scale is None else scale[mt.name]
                truth = states[mt.name][k + 1]
                m.append((state_delta(mt, truth, s_hat[mt.name]) / unit).pow(2).reshape(-1))
                b.append((state_delta(mt, truth, states[mt.name][0]) / unit).pow(2).reshape(-1))
            model_err.append(torch.cat(m).mean())
            base_err.append(torch.cat(b).mean())
        return torch.stack(model_err), torch.stack(base_err)


@torch.no_grad()
def normalisation_stats(catalog: Catalog, states: Mapping[str, Tensor], actions: Mapping[str, Tensor]
                        ) -> dict[str, dict[str, Tensor]]:
    """Per type mean/std of model inputs and one-step deltas from [H+1, n_t, S] / [H, n_t, A] windows."""
    stats: dict[str, dict[str, Tensor]] = {}
    for mt in catalog.types:
        s, a = states[mt.name], actions[mt.name]
        if s.shape[-2] == 0:
            continue
        x = torch.cat([model_state(mt, s[:-1]), a], dim=-1)
        x = x.reshape(-1, x.shape[-1])
        d = state_delta(mt, s[:-1], s[1:]).reshape(-1, s.shape[-1])
        stats[mt.name] = {"in_mean": x.mean(0), "in_std": x.std(0), "out_mean": d.mean(0), "out_std": d.std(0)}
    return stats

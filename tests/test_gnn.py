"""The modular GNN and its graph batches."""

from __future__ import annotations

import random
from collections.abc import Mapping

import pytest
import torch

import policy.gnn as gnn_module
from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import TRAINING_DESIGNS, Design, ModuleNode, all_designs
from policy.gnn import CHUNK_ROWS, FUSE_MIN_ROWS, GNNConfig, ModularGNN, loop_forward, mlp, run_mlp
from policy.graph import GraphBatch
from policy.layouts import model_in_dims, model_out_dims, policy_in_dims, policy_out_dims

SMALL = GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32, mlp_layers=1)


def _model(cfg: GNNConfig = SMALL, seed: int = 0) -> ModularGNN:
    torch.manual_seed(seed)
    return ModularGNN(CAT, model_in_dims(CAT), model_out_dims(CAT), cfg)


def _flat_inputs(batch: GraphBatch, dims: dict[str, int], n: int, seed: int = 1) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(n, batch.flat_dim(g, dims), generator=gen) for g in range(len(batch.groups))]


def test_shapes_for_all_144_designs() -> None:
    designs = [Design.from_name(n) for n in all_designs()]
    assert len(designs) == 144
    batch = GraphBatch.from_designs(designs, [2] * len(designs))
    gnn = _model()
    ind, outd = model_in_dims(CAT), model_out_dims(CAT)
    out = gnn(batch, batch.pack(_flat_inputs(batch, ind, 2), ind))
    for t in CAT.names:
        mean, logvar = out[t]
        assert mean.shape == logvar.shape == (batch.num_modules[t], outd[t])
        assert torch.isfinite(mean).all()
        assert (logvar >= SMALL.logvar_min - 1e-4).all() and (logvar <= SMALL.logvar_max + 1e-4).all()
    flat_means = batch.unpack({t: out[t][0] for t in CAT.names}, outd)
    for (design, count), m in zip(batch.groups, flat_means, strict=True):
        assert m.shape == (count, sum(outd[x.type] for x in design.modules))


def test_policy_body_has_no_outputs() -> None:
    torch.manual_seed(0)
    pol = ModularGNN(CAT, policy_in_dims(CAT), policy_out_dims(CAT), SMALL)
    batch = GraphBatch.from_designs([Design.from_name("lnwwnl")])
    out = pol(batch, batch.pack(_flat_inputs(batch, policy_in_dims(CAT), 1), policy_in_dims(CAT)))
    assert out["body"][0].shape == (1, 0)
    assert out["leg"][0].shape == (2, 6) and out["wheel"][0].shape == (2, 4)


def test_vectorised_forward_matches_module_loop_on_mixed_batch() -> None:
    gnn = _model()
    names = ["llllll", "wnwwnw", "lwllwl", "lnwwnl", "llllll"]
    designs = [Design.from_name(n) for n in names]
    batch = GraphBatch.from_designs(designs, [3, 2, 4, 1, 2])
    ind, outd = model_in_dims(CAT), model_out_dims(CAT)
    flat = [torch.randn(c, batch.flat_dim(g, ind)) for g, (_, c) in enumerate(batch.groups)]
    out = gnn(batch, batch.pack(flat, ind))
    means = batch.unpack({t: out[t][0] for t in CAT.names}, outd)
    for (design, _), x, m in zip(batch.groups, flat, means, strict=True):
        widths = [ind[mod.type] for mod in design.modules]
        per_module = list(torch.split(x, widths, dim=-1))
        ref = torch.cat([mu for mu, _ in loop_forward(gnn, design, per_module)], dim=-1)
        torch.testing.assert_close(m, ref, rtol=1e-5, atol=1e-6)


def test_parameters_shared_and_independent_of_designs() -> None:
    gnn = ModularGNN(CAT, model_in_dims(CAT), model_out_dims(CAT))
    count = gnn.num_parameters()
    assert {k.split(".")[1] for k, _ in gnn.named_parameters()} == set(CAT.names)
    # Running on other designs creates nothing new.
    for names in (["llllll"], list(TRAINING_DESIGNS), ["wnwwnw", "lwllwl"]):
        batch = GraphBatch.from_designs([Design.from_name(n) for n in names])
        ind = model_in_dims(CAT)
        gnn(batch, batch.pack(_flat_inputs(batch, ind, 1), ind))
        assert gnn.num_parameters() == count
    assert 1_000_000 < count < 2_500_000


def test_modules_of_a_type_share_weights() -> None:
    """Identical legs with identical neighbourhoods give identical outputs."""
    gnn = _model()
    batch = GraphBatch.from_designs([Design.from_name("llllll")])
    ind = model_in_dims(CAT)
    inputs = {"body": torch.randn(1, ind["body"]), "leg": torch.randn(1, ind["leg"]).repeat(6, 1),
              "wheel": torch.zeros(0, ind["wheel"])}
    out = gnn(batch, inputs)
    # All legs see the same body message but on different body ports, and the
    # body sends a different message out of each port: outputs differ...
    assert not torch.allclose(out["leg"][0][0], out["leg"][0][1])
    # ...while the leg weights are one set: perturbing a leg weight changes every leg.
    with torch.no_grad():
        gnn.nets["leg"].out[-1].bias += 1.0
    out2 = gnn(batch, inputs)
    torch.testing.assert_close(out2["leg"][0] - out["leg"][0], torch.ones(6, 6))


def test_moving_a_module_to_another_port_changes_outputs() -> None:
    gnn = _model()
    ind = model_in_dims(CAT)
    gen = torch.Generator().manual_seed(3)
    body, leg, wheel = (torch.randn(1, ind[t], generator=gen) for t in ("body", "leg", "wheel"))

    def run(name: str) -> torch.Tensor:
        design = Design.from_name(name)
        batch = GraphBatch.from_designs([design])
        per = {"body": body, "leg": leg.repeat(batch.num_modules["leg"], 1),
               "wheel": wheel.repeat(batch.num_modules["wheel"], 1)}
        return gnn(batch, per)["body"][0]

    # Same module multiset (one leg, five wheels), leg moved from port 1 to port 2.
    assert not torch.allclose(run("lwwwww"), run("wlwwww"), atol=1e-4)


def test_listing_order_does_not_change_outputs() -> None:
    gnn = _model()
    mods = [ModuleNode("body", "body"), ModuleNode("a", "leg", "body", 1), ModuleNode("b", "wheel", "body", 2),
            ModuleNode("c", "leg", "body", 4), ModuleNode("d", "wheel", "body", 6)]
    shuffled = mods[:]
    random.Random(0).shuffle(shuffled)
    ind = model_in_dims(CAT)
    gen = torch.Generator().manual_seed(5)
    per_uid = {m.uid: torch.randn(1, ind[m.type], generator=gen) for m in mods}
    results = []
    for listing in (mods, shuffled):
        design = Design.from_modules(listing)
        batch = GraphBatch.from_designs([design])
        flat = torch.cat([per_uid[m.uid] for m in design.modules], dim=-1)
        out = gnn(batch, batch.pack([flat], ind))
        means = batch.unpack({t: out[t][0] for t in CAT.names}, model_out_dims(CAT))[0]
        widths = [model_out_dims(CAT)[m.type] for m in design.modules]
        split = dict(zip([m.uid for m in design.modules], torch.split(means, widths, dim=-1), strict=True))
        results.append(split)
    for uid in per_uid:
        torch.testing.assert_close(results[0][uid], results[1][uid])


def test_graph_batch_is_cached_and_pack_round_trips() -> None:
    designs = [Design.from_name(n) for n in TRAINING_DESIGNS]
    a = GraphBatch.from_designs(designs, [5] * 12)
    assert GraphBatch.from_designs(designs, [5] * 12) is a
    ind = model_in_dims(CAT)
    flat = _flat_inputs(a, ind, 5)
    back = a.unpack(a.pack(flat, ind), ind)
    for x, y in zip(flat, back, strict=True):
        assert torch.equal(x, y)
    assert a.num_graphs == 60


def test_bad_batches_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one design"):
        GraphBatch.from_designs([])
    with pytest.raises(ValueError, match="one non-negative count"):
        GraphBatch.from_designs([Design.from_name("llllll")], [1, 2])


def _plain_mlp(seq: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    for layer in seq:
        x = layer(x)
    return x


@pytest.mark.parametrize("rows", [7, CHUNK_ROWS, 2 * CHUNK_ROWS + 3])
@pytest.mark.parametrize("input_grad", [False, True])
def test_fused_mlp_gives_the_plain_layers_values_and_gradients(rows: int, input_grad: bool,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gnn_module, "FUSE_MIN_ROWS", 1)
    torch.manual_seed(0)
    seq = mlp(5, 4, 24, 2)
    x = torch.randn(rows, 5, requires_grad=input_grad)
    target = torch.randn(rows, 4)
    params = list(seq.parameters())
    grads = []
    for fn in (run_mlp, _plain_mlp):
        out = fn(seq, x)
        assert (out.grad_fn is not None and "FusedMLP" in type(out.grad_fn).__name__) == (fn is run_mlp)
        torch.autograd.backward([out], [target])
        grads.append([p.grad.clone() for p in params] + ([x.grad.clone()] if input_grad else []))  # type: ignore[union-attr]
        seq.zero_grad(set_to_none=True)
        x.grad = None
    for a, b in zip(*grads, strict=True):
        # a gradient is a float32 sum over the rows, chunk by chunk here and in one product there: its rounding
        # error grows with its size (8195 rows: about 2e-5 from a float64 reference for either path at |g| ~ 10-100),
        # so the tolerance is relative to the largest entry; a lost or doubled chunk is off by O(|g|)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * max(1.0, float(b.abs().max())))


def test_fused_mlp_steps_aside_under_torch_func() -> None:
    """jvp and vmap over run_mlp use plain ops (the fused node has no forward-mode rule) and agree with autograd."""
    from torch.func import jacfwd, jacrev, vmap

    torch.manual_seed(0)
    seq = mlp(3, 2, 16, 2)
    x = torch.randn(CHUNK_ROWS + 5, 3)
    fwd = vmap(jacfwd(lambda v: run_mlp(seq, v[None])[0]))(x)
    rev = vmap(jacrev(lambda v: run_mlp(seq, v[None])[0]))(x)
    torch.testing.assert_close(fwd, rev, rtol=1e-5, atol=1e-6)
    xs = x[:4].clone().requires_grad_(True)
    rows = [torch.autograd.grad(run_mlp(seq, xs)[:, j].sum(), xs)[0] for j in range(2)]
    torch.testing.assert_close(torch.stack(rows, dim=1), rev[:4], rtol=1e-5, atol=1e-6)


def _plain_step(net: torch.nn.Module, x: torch.Tensor, incoming: torch.Tensor, h: torch.Tensor,
                c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gates = net.cell(torch.cat([incoming, x, h], dim=-1))  # type: ignore[operator]
    i, f, g, o = gates.chunk(4, dim=-1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    h = torch.sigmoid(o) * torch.tanh(c)
    return x + _plain_mlp(net.update, h), h, c  # type: ignore[arg-type]


@pytest.mark.parametrize("first", [False, True])
@pytest.mark.parametrize("type_name", ["body", "leg"])
def test_fused_cell_gives_the_plain_ops_values_and_gradients(first: bool, type_name: str) -> None:
    gnn = _model()
    net = gnn.net(type_name)
    cfg, rows = SMALL, CHUNK_ROWS + 9
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(rows, cfg.internal, generator=gen, requires_grad=True)
    incoming = torch.randn(rows, net.num_ports * cfg.message, generator=gen, requires_grad=True)
    if first:
        h, c = torch.zeros(rows, cfg.lstm_hidden), torch.zeros(rows, cfg.lstm_hidden)
    else:
        h = torch.randn(rows, cfg.lstm_hidden, generator=gen, requires_grad=True)
        c = torch.randn(rows, cfg.lstm_hidden, generator=gen, requires_grad=True)
    weights = [torch.randn(rows, n, generator=gen) for n in (cfg.internal, cfg.lstm_hidden, cfg.lstm_hidden)]
    leaves = [x, incoming] + ([] if first else [h, c]) + list(net.parameters())
    results = []
    for fused in (True, False):
        outs = net.step(x, incoming, h, c, first=first) if fused else _plain_step(net, x, incoming, h, c)
        if fused:
            assert "FusedCell" in type(outs[1].grad_fn).__name__
        loss = sum((((o * wt) ** 2).sum() for o, wt in zip(outs, weights, strict=True)), torch.zeros(()))
        results.append((outs, torch.autograd.grad(loss, leaves, allow_unused=True)))
    for a, b in zip(results[0][0], results[1][0], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(results[0][1], results[1][1], strict=True):
        if b is None:
            assert a is None or not a.any()
        else:  # sums over 4,000 rows in another order: compare with the gradient's scale
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))


def _group_inputs(batch: GraphBatch, dims: dict[str, int], seed: int = 1) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(c, batch.flat_dim(g, dims), generator=gen) for g, (_, c) in enumerate(batch.groups)]


def _node_names(t: torch.Tensor) -> set[str]:
    seen, todo, names = set(), [t.grad_fn], set()
    while todo:
        node = todo.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        names.add(type(node).__name__)
        todo += [n for n, _ in node.next_functions]
    return names


def test_fused_training_gradients_match_plain_ops(monkeypatch: pytest.MonkeyPatch) -> None:
    """Over a whole mixed batch the fused nodes' gradients equal those of the plain ops (torch.func.grad uses them)."""
    from torch.func import functional_call, grad

    monkeypatch.setattr(gnn_module, "FUSE_MIN_ROWS", 1)
    gnn = _model()
    batch = GraphBatch.from_designs([Design.from_name(n) for n in ("llllll", "wnwwnw", "lnwwnl")], [5, 3, 4])
    ind = model_in_dims(CAT)
    inputs = batch.pack(_group_inputs(batch, ind), ind)

    def loss(params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        out = functional_call(gnn, dict(params), (batch, inputs))
        return sum(((o[0] ** 2).sum() + o[1].exp().sum() for o in out.values()), torch.zeros(()))

    params = dict(gnn.named_parameters())
    value = loss(params)
    fused = torch.autograd.grad(value, list(params.values()))
    assert {"_FusedMLPBackward", "_FusedCellBackward"} <= _node_names(value)
    plain = grad(loss)(params)
    for (name, _), a in zip(params.items(), fused, strict=True):
        torch.testing.assert_close(a, plain[name], rtol=1e-4, atol=1e-5, msg=name)


def test_forward_tensors_matches_forward() -> None:
    gnn = _model()
    batch = GraphBatch.from_designs([Design.from_name(n) for n in ("llllll", "lwllwl")], [3, 2])
    ind = model_in_dims(CAT)
    inputs = batch.pack(_group_inputs(batch, ind), ind)
    a, b = gnn(batch, inputs), gnn.forward_tensors(batch.incoming_src, inputs)
    for t in b:
        torch.testing.assert_close(a[t], b[t])


def test_small_inputs_skip_the_fused_nodes() -> None:
    """Below FUSE_MIN_ROWS rows (the per-module loop at small batch) the step records plain ops."""
    net = _model().net("leg")
    rows = FUSE_MIN_ROWS - 1
    x = torch.randn(rows, SMALL.internal, requires_grad=True)
    incoming, h = torch.randn(rows, SMALL.message), torch.zeros(rows, SMALL.lstm_hidden)
    out, h_new, _ = net.step(x, incoming, h, h, first=True)
    assert not any("Fused" in n for n in _node_names(out) | _node_names(h_new))
    big = torch.randn(FUSE_MIN_ROWS, SMALL.internal, requires_grad=True)
    out, h_new, _ = net.step(big, incoming[:1].expand(FUSE_MIN_ROWS, -1), h[:1].expand(FUSE_MIN_ROWS, -1),
                             h[:1].expand(FUSE_MIN_ROWS, -1), first=True)
    assert {"_FusedMLPBackward", "_FusedCellBackward"} <= _node_names(out)

"""ONNX graphs of a trained TRFP model, built node by node from the PyTorch weights.

Building the graphs by hand (instead of tracing) keeps them small and readable and lets
``policy.onnx`` hold the sampler as an ONNX ``Loop`` with a runtime number of steps: the
tracing exporters unroll Python loops. Three graphs:

- ``actor``: ``(obs [B,D], u [B,A], t [B,1]) -> (velocity [B,A], sigma [B,A])``;
- ``critic``: ``(obs [B,D], action [B,A]) -> (q1 [B], q2 [B])``;
- ``policy``: ``(obs [B,D], noise [B,N,A], steps []) -> (action [B,A], q_value [B])``, the
  deterministic sampler of ``model_format.transport_plan`` and Q-guided selection
  (``steps == 1`` runs a flat one-step branch, any other count the Loop).
"""

from __future__ import annotations

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from model_format import TIME_TOLERANCE, ModelCard
from training.algo.networks import LOG_SIGMA_MAX, LOG_SIGMA_MIN, TIME_FREQUENCIES, FlowActor, TwinCritic, VelocityFields

OPSET = 18
FLOAT = TensorProto.FLOAT


class GraphBuilder:
    """Collects nodes and initializers, with unique names."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0
        self._shared: dict[str, str] = {}

    def name(self, hint: str) -> str:
        """A fresh value name."""
        self._count += 1
        return f"{hint}_{self._count}"

    def const(self, hint: str, value: np.ndarray) -> str:
        """An initializer holding ``value``."""
        name = self.name(hint)
        self.initializers.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def shared(self, name: str, value: np.ndarray) -> str:
        """An initializer made once under a fixed name and reused (constants)."""
        if name not in self._shared:
            self._shared[name] = self.const(name, value)
        return self._shared[name]

    def op(self, op_type: str, inputs: list[str], n_out: int = 1, **attrs) -> str | list[str]:
        """Append a node; returns its output name (or names if ``n_out > 1``)."""
        outs = [self.name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, **attrs))
        return outs[0] if n_out == 1 else outs

    def sub(self) -> GraphBuilder:
        """A builder for a subgraph: its own nodes, names continuing this builder's."""
        child = GraphBuilder()
        child._count = self._count + 100_000
        child.initializers = self.initializers  # weights live in the main graph
        child._shared = self._shared
        self._count += 200_000
        return child


def mish(g: GraphBuilder, x: str) -> str:
    """Mish as x * n / (n + 2), n = e (e + 2), e = exp(min(x, 20)): tanh(softplus(x)) with one Exp.

    ONNX Runtime's Mish and Softplus kernels ran 8x slower than this on the dev machine
    (4.2 ms against 0.53 ms on 1024x256); the value is the same (mish(x) = x beyond 20).
    """
    e = g.op("Exp", [g.op("Min", [x, g.shared("mish_cap", np.array(20.0, np.float32))])])
    two = g.shared("two", np.array(2.0, np.float32))
    n = g.op("Mul", [e, g.op("Add", [e, two])])
    return g.op("Mul", [x, g.op("Div", [n, g.op("Add", [n, two])])])


def _linear_layers(actor: FlowActor) -> list[tuple[np.ndarray, np.ndarray]]:
    return [
        (layer.weight.detach().cpu().numpy().astype(np.float32), layer.bias.detach().cpu().numpy().astype(np.float32))
        for layer in actor.linear_layers()
    ]


class ActorWeights:
    """The actor's weights as initializers, shared by every place the actor is called."""

    def __init__(self, g: GraphBuilder, actor: FlowActor):
        layers = _linear_layers(actor)
        self.act_dim = actor.act_dim
        self.freqs = g.const("time_freqs", np.array([TIME_FREQUENCIES], dtype=np.float32))
        self.hidden = [(g.const("actor_w", w), g.const("actor_b", b)) for w, b in layers[:-1]]
        w, b = layers[-1]
        a = actor.act_dim
        self.head_v = (g.const("actor_wv", w[:a]), g.const("actor_bv", b[:a]))
        self._sigma_head = (w[a:], b[a:])  # made an initializer only where sigma is used

    def trunk(self, g: GraphBuilder, obs: str, u: str, t: str) -> str:
        """Hidden features of ``[obs, u, t, sin(w t), cos(w t)]`` (``FlowActor.forward``)."""
        wt = g.op("Mul", [t, self.freqs])
        x = g.op("Concat", [obs, u, t, g.op("Sin", [wt]), g.op("Cos", [wt])], axis=1)
        for w, b in self.hidden:
            x = mish(g, g.op("Gemm", [x, w, b], transB=1))
        return x

    def velocity(self, g: GraphBuilder, obs: str, u: str, t: str) -> str:
        """The velocity head only (deterministic transport needs no sigma)."""
        return g.op("Gemm", [self.trunk(g, obs, u, t), *self.head_v], transB=1)

    def velocity_sigma(self, g: GraphBuilder, obs: str, u: str, t: str) -> tuple[str, str]:
        """Both heads; sigma = exp(log-sigma squashed into [LOG_SIGMA_MIN, LOG_SIGMA_MAX])."""
        h = self.trunk(g, obs, u, t)
        velocity = g.op("Gemm", [h, *self.head_v], transB=1)
        w_s, b_s = self._sigma_head
        raw = g.op("Gemm", [h, g.const("actor_ws", w_s), g.const("actor_bs", b_s)], transB=1)
        half_range = g.const("half_range", np.array(0.5 * (LOG_SIGMA_MAX - LOG_SIGMA_MIN), np.float32))
        low = g.const("log_sigma_min", np.array(LOG_SIGMA_MIN, np.float32))
        one = g.const("one", np.array(1.0, np.float32))
        log_sigma = g.op("Add", [low, g.op("Mul", [half_range, g.op("Add", [g.op("Tanh", [raw]), one])])])
        return velocity, g.op("Exp", [log_sigma])


class CriticWeights:
    """The twin critics' weights as initializers."""

    def __init__(self, g: GraphBuilder, critic: TwinCritic):
        self.layers = [
            [
                (
                    g.const(f"q{j + 1}_w", w.detach().cpu().numpy()[j]),
                    g.const(f"q{j + 1}_b", b.detach().cpu().numpy()[j, 0]),
                )
                for w, b in zip(critic.weights, critic.biases)
            ]
            for j in range(2)
        ]
        self.flat = g.const("flat_shape", np.array([-1], dtype=np.int64))

    def q_values(self, g: GraphBuilder, obs: str, action: str) -> tuple[str, str]:
        """q1, q2 of shape [B]."""
        x0 = g.op("Concat", [obs, action], axis=1)
        outs = []
        for layers in self.layers:
            x = x0
            for i, (w, b) in enumerate(layers):
                x = g.op("Gemm", [x, w, b])  # weights stored [in, out]
                if i < len(layers) - 1:
                    x = mish(g, x)
            outs.append(g.op("Reshape", [x, self.flat]))
        return outs[0], outs[1]


def _model(g: GraphBuilder, name: str, inputs, outputs, metadata: dict[str, str]) -> onnx.ModelProto:
    graph = helper.make_graph(g.nodes, name, inputs, outputs, initializer=g.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="trfp")
    model.ir_version = 8  # widely supported by ONNX Runtime releases
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    return model


def _io(name: str, shape: list) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, FLOAT, shape)


def actor_model(actor: FlowActor, metadata: dict[str, str]) -> onnx.ModelProto:
    """One evaluation of the flow actor."""
    g = GraphBuilder()
    weights = ActorWeights(g, actor)
    velocity, sigma = weights.velocity_sigma(g, "obs", "u", "t")
    g.nodes.append(helper.make_node("Identity", [velocity], ["velocity"]))
    g.nodes.append(helper.make_node("Identity", [sigma], ["sigma"]))
    a, d = actor.act_dim, actor.obs_dim
    return _model(
        g,
        "trfp_actor",
        [_io("obs", ["batch", d]), _io("u", ["batch", a]), _io("t", ["batch", 1])],
        [_io("velocity", ["batch", a]), _io("sigma", ["batch", a])],
        metadata,
    )


def prefix_actor_model(ode_actor: FlowActor, metadata: dict[str, str]) -> onnx.ModelProto:
    """One evaluation of a separate prefix field v_ode: ``(obs, u, t) -> velocity``."""
    g = GraphBuilder()
    velocity = ActorWeights(g, ode_actor).velocity(g, "obs", "u", "t")
    g.nodes.append(helper.make_node("Identity", [velocity], ["velocity"]))
    a, d = ode_actor.act_dim, ode_actor.obs_dim
    return _model(
        g,
        "trfp_prefix_actor",
        [_io("obs", ["batch", d]), _io("u", ["batch", a]), _io("t", ["batch", 1])],
        [_io("velocity", ["batch", a])],
        metadata,
    )


def critic_model(critic: TwinCritic, obs_dim: int, act_dim: int, metadata: dict[str, str]) -> onnx.ModelProto:
    """The twin critics."""
    g = GraphBuilder()
    q1, q2 = CriticWeights(g, critic).q_values(g, "obs", "action")
    g.nodes.append(helper.make_node("Identity", [q1], ["q1"]))
    g.nodes.append(helper.make_node("Identity", [q2], ["q2"]))
    return _model(
        g,
        "trfp_critic",
        [_io("obs", ["batch", obs_dim]), _io("action", ["batch", act_dim])],
        [_io("q1", ["batch"]), _io("q2", ["batch"])],
        metadata,
    )


def _candidate_rows(g: GraphBuilder, obs_dim: int, act_dim: int) -> tuple[str, str, str, str, str]:
    """B and N from ``noise``, every observation repeated per candidate [B*N, D], the
    candidates' u0 [B*N, A] and a column of ones [B*N, 1] (for the time inputs)."""
    i64 = lambda hint, v: g.const(hint, np.array(v, dtype=np.int64))  # noqa: E731
    noise_shape = g.op("Shape", ["noise"])
    b = g.op("Slice", [noise_shape, i64("s0", [0]), i64("s1", [1])])
    n = g.op("Slice", [noise_shape, i64("s1b", [1]), i64("s2", [2])])
    bn = g.op("Mul", [b, n])
    expanded = g.op(
        "Expand", [g.op("Unsqueeze", ["obs", i64("ax1", [1])]), g.op("Concat", [b, n, i64("d", [obs_dim])], axis=0)]
    )
    obs_rep = g.op("Reshape", [expanded, g.op("Concat", [bn, i64("d2", [obs_dim])], axis=0)])
    u0 = g.op("Reshape", ["noise", g.op("Concat", [bn, i64("a", [act_dim])], axis=0)])
    ones_col = g.op(
        "ConstantOfShape",
        [g.op("Concat", [bn, i64("one_i", [1])], axis=0)],
        value=helper.make_tensor("v", FLOAT, [1], [1.0]),
    )
    return b, n, obs_rep, u0, ones_col


def _branch(builder: GraphBuilder, name: str, output: str) -> onnx.GraphProto:
    """The nodes of ``builder`` as an If branch with one output."""
    return helper.make_graph(builder.nodes, name, [], [helper.make_tensor_value_info(output, FLOAT, None)])


def _transport_step(
    g: GraphBuilder,
    sde_w: ActorWeights,
    ode_w: ActorWeights,
    separate: bool,
    card: ModelCard,
    n_prefix: str,
    obs_rep: str,
    ones_col: str,
) -> onnx.GraphProto:
    """The Loop body ``(iteration, cond, u) -> (cond, u_next)``: one step of the step rule.

    Iterations ``i < n_prefix`` (``steps - L``) are prefix steps from ``i (K-L) / (n_prefix
    K)`` to the next, Heun when the solver is Heun, by v_ode; the last L are the tail's
    Euler steps on its trained grid ``(K-L+j)/K``, by v_sde, the noise dropped.
    """
    f32 = lambda hint, v: g.const(hint, np.array(v, dtype=np.float32))  # noqa: E731
    i64 = lambda hint, v: g.const(hint, np.array(v, dtype=np.int64))  # noqa: E731
    k, tail = card.sampler.steps, card.sampler.tail
    body = g.sub()
    is_prefix = body.op("Less", ["iter", n_prefix])
    # Prefix times: one float division of exact integers, as transport_plan computes them
    # (Max(., 1) keeps the unused division finite when there is no prefix, L = K).
    prefix_cells = body.op("Mul", [body.op("Max", [n_prefix, i64("one_i", 1)]), i64("k_i", k)])
    per_prefix = body.op("Cast", [prefix_cells], to=FLOAT)

    def prefix_t(i: str) -> str:  # i (K-L) / (n_prefix K)
        return body.op("Div", [body.op("Cast", [body.op("Mul", [i, i64("width_i", k - tail)])], to=FLOAT), per_prefix])

    tail_index = body.op("Add", [body.op("Sub", ["iter", n_prefix]), i64("tail_start_i", k - tail)])

    def tail_t(i: str) -> str:  # i / K
        return body.op("Div", [body.op("Cast", [i], to=FLOAT), f32("k_f", float(k))])

    next_iter = body.op("Add", ["iter", i64("step_i", 1)])
    t0 = body.op("Where", [is_prefix, prefix_t("iter"), tail_t(tail_index)])
    t1 = body.op("Where", [is_prefix, prefix_t(next_iter), tail_t(body.op("Add", [tail_index, i64("next_i", 1)]))])
    dt = body.op("Sub", [t1, t0])
    t0_col, t1_col = body.op("Mul", [ones_col, t0]), body.op("Mul", [ones_col, t1])
    use_heun = body.op("And", [g.const("heun_solver", np.array(card.sampler.solver == "heun")), is_prefix])
    heun = body.sub()
    v0 = ode_w.velocity(heun, obs_rep, "u_in", t0_col)
    v1 = ode_w.velocity(heun, obs_rep, heun.op("Add", ["u_in", heun.op("Mul", [v0, dt])]), t1_col)
    heun.nodes.append(helper.make_node("Mul", [heun.op("Add", [v0, v1]), f32("half", 0.5)], ["v_heun"]))
    euler = body.sub()
    if separate:
        ode_branch, sde_branch = euler.sub(), euler.sub()
        ode_branch.nodes.append(
            helper.make_node("Identity", [ode_w.velocity(ode_branch, obs_rep, "u_in", t0_col)], ["v_ode_step"])
        )
        sde_branch.nodes.append(
            helper.make_node("Identity", [sde_w.velocity(sde_branch, obs_rep, "u_in", t0_col)], ["v_sde_step"])
        )
        euler_v = euler.op(
            "If",
            [is_prefix],
            then_branch=_branch(ode_branch, "ode_euler", "v_ode_step"),
            else_branch=_branch(sde_branch, "sde_euler", "v_sde_step"),
        )
    else:
        euler_v = sde_w.velocity(euler, obs_rep, "u_in", t0_col)
    euler.nodes.append(helper.make_node("Identity", [euler_v], ["v_euler"]))
    velocity = body.op(
        "If",
        [use_heun],
        then_branch=_branch(heun, "heun_step", "v_heun"),
        else_branch=_branch(euler, "euler_step", "v_euler"),
    )
    body.nodes.append(helper.make_node("Add", ["u_in", body.op("Mul", [velocity, dt])], ["u_out"]))
    body.nodes.append(helper.make_node("Identity", ["cond_in"], ["cond_out"]))
    return helper.make_graph(
        body.nodes,
        "transport_step",
        [
            helper.make_tensor_value_info("iter", TensorProto.INT64, []),
            helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
            helper.make_tensor_value_info("u_in", FLOAT, None),
        ],
        [
            helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("u_out", FLOAT, None),
        ],
    )


def _one_step(
    g: GraphBuilder, ode_w: ActorWeights, sde_w: ActorWeights, card: ModelCard, obs_rep: str, u0: str, ones_col: str
) -> GraphBuilder:
    """``steps == 1`` (one-step sampling, what a control loop runs) without the Loop: a flat
    branch with the one step from t = 0 to 1, ~0.05 ms cheaper per call here. It is a
    prefix step (v_ode) unless L = K leaves no prefix (``transport_plan``'s rule)."""
    f32 = lambda hint, v: g.const(hint, np.array(v, dtype=np.float32))  # noqa: E731
    single = g.sub()
    field = ode_w if card.sampler.prefix_end > TIME_TOLERANCE else sde_w
    v_one = field.velocity(single, obs_rep, u0, single.op("Mul", [ones_col, f32("zero_f", 0.0)]))
    if card.sampler.solver == "heun" and 1.0 <= card.sampler.prefix_end + TIME_TOLERANCE:  # Heun only in the prefix
        v_end = field.velocity(single, obs_rep, single.op("Add", [u0, v_one]), ones_col)
        v_one = single.op("Mul", [single.op("Add", [v_one, v_end]), f32("half_one", 0.5)])
    single.nodes.append(helper.make_node("Add", [u0, v_one], ["u_one"]))
    return single


def _select_best(
    g: GraphBuilder, critic_w: CriticWeights, card: ModelCard, u_end: str, obs_rep: str, b: str, n: str
) -> None:
    """Squash into the box, score every candidate by min(q1, q2), output the best per observation."""
    i64 = lambda hint, v: g.const(hint, np.array(v, dtype=np.int64))  # noqa: E731
    f32 = lambda hint, v: g.const(hint, np.array(v, dtype=np.float32))  # noqa: E731
    a = card.act_dim
    low, high = np.array(card.action.low, np.float32), np.array(card.action.high, np.float32)
    actions = g.op(
        "Add", [g.op("Mul", [g.op("Tanh", [u_end]), f32("scale", (high - low) / 2)]), f32("bias", (high + low) / 2)]
    )
    # ONNX Runtime's Tanh can overshoot 1 by a few ulp: clip so actions never leave the box.
    actions = g.op("Max", [g.op("Min", [actions, f32("high", high)]), f32("low", low)])
    q1, q2 = critic_w.q_values(g, obs_rep, actions)
    q = g.op("Reshape", [g.op("Min", [q1, q2]), g.op("Concat", [b, n], axis=0)])
    best = g.op("ArgMax", [q], axis=1, keepdims=1)
    g.nodes.append(helper.make_node("Reshape", [g.op("GatherElements", [q, best], axis=1), critic_w.flat], ["q_value"]))
    actions_3d = g.op("Reshape", [actions, g.op("Concat", [b, n, i64("a3", [a])], axis=0)])
    index = g.op(
        "Expand",
        [g.op("Unsqueeze", [best, i64("ax2", [2])]), g.op("Concat", [b, i64("one_j", [1]), i64("a4", [a])], axis=0)],
    )
    chosen = g.op("GatherElements", [actions_3d, index], axis=1)
    g.nodes.append(helper.make_node("Reshape", [chosen, g.op("Concat", [b, i64("a5", [a])], axis=0)], ["action"]))


def policy_model(
    actor: FlowActor | VelocityFields, critic: TwinCritic, card: ModelCard, metadata: dict[str, str]
) -> onnx.ModelProto:
    """Deterministic transport for a runtime number of steps, then Q-guided selection.

    ``steps`` follows ``model_format.transport_plan``'s rule (format version 2): the
    first ``steps - L`` integrate the ODE prefix by v_ode (Heun when the solver is Heun),
    the last L are the tail's Euler steps on its trained grid by v_sde, noise dropped (the
    same weights with a shared prefix); ``steps == 1`` is the one-step branch. Step counts
    the rule refuses are refused by every runtime before this graph runs.
    Candidate ``j`` of observation ``b`` starts from ``noise[b, j]``; the action with the
    largest min(q1, q2) is returned.
    """
    fields = VelocityFields.of(actor)
    g = GraphBuilder()
    sde_w = ActorWeights(g, fields.sde)
    ode_w = ActorWeights(g, fields.ode) if fields.separate else sde_w
    critic_w = CriticWeights(g, critic)
    b, n, obs_rep, u0, ones_col = _candidate_rows(g, card.obs_dim, card.act_dim)
    n_prefix = g.op("Sub", ["steps", g.const("tail_steps", np.array(card.sampler.tail, dtype=np.int64))])
    body = _transport_step(g, sde_w, ode_w, fields.separate, card, n_prefix, obs_rep, ones_col)
    single = _one_step(g, ode_w, sde_w, card, obs_rep, u0, ones_col)
    multi = g.sub()
    multi.nodes.append(helper.make_node("Loop", ["steps", "", u0], ["u_loop"], body=body))
    u_end = g.op(
        "If",
        [g.op("Equal", ["steps", g.const("one_step", np.array(1, dtype=np.int64))])],
        then_branch=_branch(single, "one_step", "u_one"),
        else_branch=_branch(multi, "transport", "u_loop"),
    )
    _select_best(g, critic_w, card, u_end, obs_rep, b, n)
    return _model(
        g,
        "trfp_policy",
        [
            _io("obs", ["batch", card.obs_dim]),
            _io("noise", ["batch", "candidates", card.act_dim]),
            helper.make_tensor_value_info("steps", TensorProto.INT64, []),
        ],
        [_io("action", ["batch", card.act_dim]), _io("q_value", ["batch"])],
        metadata,
    )


def _initializers(model: onnx.ModelProto, prefix: str) -> list[np.ndarray]:
    return [numpy_helper.to_array(i) for i in model.graph.initializer if i.name.rsplit("_", 1)[0] == prefix]


def load_actor_weights(model: onnx.ModelProto, actor: FlowActor) -> None:
    """Copy the weights of an exported ``actor.onnx`` (or ``prefix_actor.onnx``, which has
    no sigma head) into ``actor``: the inverse of ``ActorWeights`` (initializers in layer
    order)."""
    weights, biases = _initializers(model, "actor_w"), _initializers(model, "actor_b")
    weights.append(np.concatenate(_initializers(model, "actor_wv") + _initializers(model, "actor_ws")))
    biases.append(np.concatenate(_initializers(model, "actor_bv") + _initializers(model, "actor_bs")))
    layers = actor.linear_layers()
    if len(layers) != len(weights) or any(layer.weight.shape != w.shape for layer, w in zip(layers, weights)):
        raise ValueError(f"{model.graph.name}'s layers do not fit the actor's sizes")
    with torch.no_grad():
        for layer, w, b in zip(layers, weights, biases):
            layer.weight.copy_(torch.as_tensor(np.array(w)))
            layer.bias.copy_(torch.as_tensor(np.array(b)))


def load_critic_weights(model: onnx.ModelProto, critic: TwinCritic) -> None:
    """Copy the weights of an exported ``critic.onnx`` into ``critic``."""
    with torch.no_grad():
        for j in range(2):
            for param, w in zip(critic.weights, _initializers(model, f"q{j + 1}_w"), strict=True):
                param[j].copy_(torch.as_tensor(np.array(w)))
            for param, b in zip(critic.biases, _initializers(model, f"q{j + 1}_b"), strict=True):
                param[j, 0].copy_(torch.as_tensor(np.array(b)))


def load_onnx_weights(actor_path, critic_path, actor: FlowActor, critic: TwinCritic) -> None:
    """Copy the weights of an exported ``actor.onnx`` / ``critic.onnx`` (paths) into torch
    modules; used to start benchmarks from trained values (their subnormals are what slowed
    long runs)."""
    load_actor_weights(onnx.load(str(actor_path)), actor)
    load_critic_weights(onnx.load(str(critic_path)), critic)

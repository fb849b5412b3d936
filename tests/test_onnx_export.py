"""ONNX export of a policy's target actor (``study export-onnx``): onnxruntime against the JAX policy.

Tiny toy_a -> toy_b policies (19 -> 20 joints, so the alignment maps are not the identity) of every
backbone and method, their PEFT modules set to random values (they start as the identity, which
would hide a module the graph dropped) and a random observation normalizer. The JAX side is the
evaluation's policy: ``train.make_train``'s ``act`` clipped to +-100, then ``Env.ctrl``.
"""

from __future__ import annotations

import json
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest

from study import align, cli, schema
from study.evaluation import evaluate
from study.export import onnx as onnx_export
from study.motions import synthetic
from study.policy import nets, peft
from study.rl import checkpoint, env as env_mod, policy_file, ppo, train
from study.rl.cell import NetConfig
from study.robots import model as robots

TOL = 1e-5  # max abs difference, ONNX vs JAX (actions and rad)
NET = NetConfig(hidden=(32, 32), d_model=16, n_layers=2, n_heads=2, enc_hidden=(32,))
ENV = env_mod.EnvConfig(history=3, future_frames=2)  # future_dt 0.1 s


def _cell(backbone: str, method: str, scope: str = "S9", target: str = "toy_b") -> train.Cell:
    kw = dict(source="toy_a", target=target, backbone=backbone, method=method, num_envs=4, iterations=1,
              ppo=ppo.PPOConfig(num_steps=4, minibatches=2), net=NET, env=ENV, rank=4, max_rank=8, alpha=8.0,
              critic_rank=4, critic_alpha=4.0, adapter_dim=4, prefix_len=3)
    if method == "scratch":
        return train.Cell(**{**kw, "target": "toy_a", "scope": "-"})
    return train.Cell(**kw, source_ckpt="(in memory)", scope=scope if method in peft.PEFT_METHODS else "-")


def _policy(path, cell: train.Cell, seed: int = 0, out_gain: float = 30.0) -> dict:
    """A random policy tree of ``cell`` written at ``path``: its actor's output layer scaled up (actions of
    about 1 instead of 0.01), its PEFT modules and normalizer random."""
    spec = policy_file.net_spec(cell, robots.load(cell.source))
    base = nets.init(jax.random.key(seed), spec)
    base = eqx.tree_at(lambda n: n.actor.out.w, base, base.actor.out.w * out_gain)
    net = peft.adapt(jax.random.key(seed + 1), base, cell.peft_spec, peft.masks(cell.peft_spec))
    leaves, treedef = jax.tree.flatten(net)
    keys = jax.random.split(jax.random.key(seed + 2), len(leaves))
    leaves = [x + 0.05 * jax.random.normal(k, x.shape) if r == "delta" else x
              for x, r, k in zip(leaves, jax.tree.leaves(peft.roles(net)), keys)]
    net = jax.tree.unflatten(treedef, leaves)
    norm = policy_file.like(spec, cell.peft_spec)["norm"]  # shapes only
    ks = iter(jax.random.split(jax.random.key(seed + 3), 6))
    norm = {"mean": {g: 0.5 * jax.random.normal(next(ks), v.shape) for g, v in norm["mean"].items()},
            "var": {g: jnp.exp(jax.random.normal(next(ks), v.shape)) for g, v in norm["var"].items()},
            "count": jnp.float32(100.0)}
    tree = jax.device_get({"net": net, "log_std": jnp.zeros((spec.action_dim,), jnp.float32), "norm": norm})
    checkpoint.save(path, tree, policy_file.config(cell), 3, extra={"status": 0})
    return tree


def _jax_policy(cell: train.Cell, tree: dict, net=None):
    """The evaluation's policy of ``tree`` (or of ``net`` in its place): obs terms (B, ...) -> (action, target)."""
    target = robots.load(cell.target)
    net = tree["net"] if net is None else net
    prog = train.make_train(cell, motions=[synthetic.synthesize(target, "stand", 1.0, seed=1)],
                            source_policy={"net": peft.unwrap(tree["net"]), "log_std": tree["log_std"],
                                           "norm": tree["norm"]})
    tr, fr = peft.partition(net, cell.peft_spec) if net is tree["net"] else eqx.partition(net, True)

    def one(o):
        a = jnp.clip(prog.act({"net": tr, "log_std": tree["log_std"]}, fr, tree["norm"], o, None), -100.0, 100.0)
        return a, prog.env.ctrl(a)
    return jax.jit(jax.vmap(one))


def _observations(target, n: int, seed: int = 0) -> dict:
    """Random observation terms of ``target`` (B, steps, size), wide enough that the normalizer clips some."""
    rng = np.random.default_rng(seed)
    sizes = schema.term_sizes(target.num_joints, len(target.tracked_bodies))
    steps = {k: ENV.future_frames if k in schema.REF_TERMS else ENV.history for k in schema.ALL_TERMS}
    return {k: (3.0 * rng.standard_normal((n, steps[k], sizes[k]))).astype(np.float32) for k in schema.ALL_TERMS}


CASES = [(b, m, "S9" if m in peft.PEFT_METHODS else "-") for b in nets.BACKBONES for m in peft.METHODS] \
    + [("mlp", "adapter", "S1")]  # S9: every actor site adapted; S1: the backbone only (the rest left out)


@pytest.mark.parametrize("backbone,method,scope", CASES, ids=[f"{b}-{m}-{s}" for b, m, s in CASES])
def test_onnx_matches_the_jax_policy(tmp_path, backbone, method, scope):
    """On 512 observations the ONNX outputs are the JAX policy's within 1e-5; for PEFT methods they are
    not the unadapted network's (the modules are in the graph), and the actions are of order 1."""
    cell = _cell(backbone, method, scope)
    tree = _policy(tmp_path / "policy.eqx", cell)
    meta = onnx_export.export(tmp_path / "policy.eqx", tmp_path / "policy.onnx")
    target = robots.load(cell.target)
    obs = _observations(target, 512)
    a_j, q_j = (np.asarray(x) for x in _jax_policy(cell, tree)(obs))
    a_o, q_o = onnx_export.run(onnx_export.session(tmp_path / "policy.onnx"),
                               onnx_export.flatten_obs(obs, onnx_export.layout_of(meta)))
    da, dq = float(np.abs(a_o - a_j).max()), float(np.abs(q_o - q_j).max())
    print(f"{backbone}/{method}/{scope}: max |ONNX - JAX| action {da:.2e}, joint target {dq:.2e} rad")
    assert a_o.shape == q_o.shape == (512, target.num_joints)
    assert da < TOL and dq < TOL
    assert 0.3 < np.abs(a_j).max() < 100.0  # not a near-zero output that any graph would match
    if method in peft.PEFT_METHODS:
        a_base, _ = _jax_policy(cell, tree, net=peft.unwrap(tree["net"]))(obs)
        assert np.abs(a_o - np.asarray(a_base)).max() > 1e-3


@pytest.fixture(scope="module")
def lora_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("lora")
    cell = _cell("mlp", "lora", "S7")
    _policy(d / "policy.eqx", cell)
    return cell, d / "policy.eqx"


def test_metadata_holds_what_a_controller_needs(lora_file, tmp_path):
    """Joint names, gains, action scale, default pose and control period of the target robot, and the
    observation layout (hand-computed offsets for toy_b: 20 joints, history 3, 2 future frames)."""
    cell, path = lora_file
    meta = onnx_export.export(path, tmp_path / "p.onnx")
    b = robots.load("toy_b")
    assert meta["robot"] == "toy_b" and meta["source_robot"] == "toy_a" and meta["method"] == "lora"
    assert meta["joint_names"] == list(b.joint_names) and len(meta["joint_names"]) == 20
    for k in ("kp", "kd", "action_scale", "default_joint_pos"):
        np.testing.assert_array_equal(meta[k], np.asarray(getattr(b, k), np.float64), err_msg=k)
    assert meta["control_dt"] == 0.02 and meta["action_clip"] == 100.0 and meta["iteration"] == 3
    obs = meta["observation"]
    assert (obs["history"], obs["future_frames"], obs["future_dt"]) == (3, 2, 0.1)
    terms = {t["name"]: t for t in obs["terms"]}
    assert [t["name"] for t in obs["terms"]] == list(schema.PROP_TERMS + schema.REF_TERMS)
    assert terms["base_ang_vel"] == {"name": "base_ang_vel", "kind": "history", "steps": 3, "size": 3, "offset": 0,
                                     "width": 9}
    assert terms["joint_pos"]["offset"] == 18 and terms["joint_pos"]["size"] == 20  # after 2 terms of 3 x 3
    assert terms["ref_joint_pos"] == {"name": "ref_joint_pos", "kind": "reference", "steps": 2, "size": 20,
                                      "offset": 3 * (3 + 3 + 20 + 20 + 20), "width": 40}
    assert obs["size"] == 3 * 66 + 2 * (20 + 20 + 6 + 3) == 296
    model = onnx.load(str(tmp_path / "p.onnx"))
    assert [i.name for i in model.graph.input] == ["obs"]
    assert [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim][1:] == [296]
    assert [o.name for o in model.graph.output] == ["action", "joint_pos_target"]
    assert {p.key for p in model.metadata_props} == set(onnx_export.METADATA_KEYS)
    assert not [n for n in model.graph.node if n.op_type not in ALLOWED_OPS]


ALLOWED_OPS = {"Slice", "Reshape", "MatMul", "Concat", "Sub", "Div", "Clip", "Add", "Mul", "Erf", "Tanh", "Round",
               "Transpose", "Where", "Softmax", "ReduceMean", "Sqrt", "Reciprocal", "Gather"}


def test_action_map_clip_scale_and_default_pose_by_hand(tmp_path):
    """An actor whose output layer is a constant c (weights 0): action = clip(Phi_action+ c, +-100) and
    target = default + action_scale * action for any observation, computed here from the alignment."""
    cell = _cell("mlp", "full")
    tree = _policy(tmp_path / "p.eqx", cell)
    c = np.linspace(-1.0, 1.0, 19).astype(np.float32)
    c[4] = 1e3  # far beyond the clip
    net = eqx.tree_at(lambda n: (n.actor.out.w, n.actor.out.b), tree["net"], (np.zeros_like(tree["net"].actor.out.w), c))
    checkpoint.save(tmp_path / "p.eqx", {**tree, "net": net}, policy_file.config(cell), 1)
    meta = onnx_export.export(tmp_path / "p.eqx", tmp_path / "p.onnx")
    b = robots.load("toy_b")
    phi_ap = align.make(robots.load("toy_a"), b).Phi_action_plus  # (20, 19)
    want_a = np.clip(phi_ap @ c.astype(np.float64), -100.0, 100.0)
    obs = onnx_export.flatten_obs(_observations(b, 4), onnx_export.layout_of(meta))
    a, q = onnx_export.run(onnx_export.session(tmp_path / "p.onnx"), obs)
    np.testing.assert_allclose(a, np.broadcast_to(want_a, a.shape), atol=1e-5)
    np.testing.assert_allclose(q, np.broadcast_to(b.default_joint_pos + b.action_scale * want_a, q.shape), atol=1e-5)
    assert (a == 100.0).any() and (np.abs(a) < 1.0).any()


def test_bad_inputs_are_one_line_errors_naming_the_file(lora_file, tmp_path):
    _, path = lora_file
    with pytest.raises(ValueError, match=r"--out .*p\.txt: write a \.onnx file"):
        onnx_export.export(path, tmp_path / "p.txt")
    other = onnx.helper.make_model(onnx.helper.make_graph(
        [onnx.helper.make_node("Identity", ["x"], ["y"])], "g",
        [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])]))
    onnx.save_model(other, str(tmp_path / "other.onnx"))
    with pytest.raises(ValueError, match=r"other\.onnx: metadata 'format' is None, not 'study-onnx-policy/1'"):
        onnx_export.metadata(tmp_path / "other.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x01junk")
    with pytest.raises(ValueError, match=r"junk\.onnx: not an ONNX model"):
        onnx_export.metadata(tmp_path / "junk.onnx")
    obs = _observations(robots.load("toy_b"), 1)
    layout = onnx_export.obs_layout(20, len(robots.load("toy_b").tracked_bodies), 3, 2)
    with pytest.raises(ValueError, match=r"observation term 'base_ang_vel' is \(1, 3, 3\); the ONNX policy takes "
                                         r"\(\.\.\., 4, 3\)"):  # history 4, not 3
        onnx_export.flatten_obs(obs, onnx_export.obs_layout(20, len(robots.load("toy_b").tracked_bodies), 4, 2))
    assert onnx_export.flatten_obs(obs, layout).shape == (1, 296)
    # a module the export does not know is refused, naming the file
    cell = _cell("mlp", "adapter")
    tree = _policy(tmp_path / "a.eqx", cell)
    odd = eqx.tree_at(lambda n: n.actor.out, tree["net"], nets.Stack((tree["net"].actor.out.base,)))
    with pytest.raises(ValueError, match=r"a\.eqx: a Stack module in the actor is not supported by the ONNX export"):
        onnx_export.build({**tree, "net": odd}, cell, train.alignment_maps(align.make("toy_a", "toy_b")),
                          robots.load("toy_b"), where=str(tmp_path / "a.eqx"))


def test_cli_export_and_bench(lora_file, tmp_path, capsys):
    """`study export-onnx` writes the file; `study bench onnx` prints the time of one step on one thread."""
    _, path = lora_file
    out = tmp_path / "deploy" / "toy_b.onnx"
    assert cli.main(["export-onnx", str(path), "--out", str(out)], modules=("study.export.onnx",)) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "toy_b (20 joints), mlp lora from toy_a; input obs (296,)" in text
    res = tmp_path / "bench.json"
    assert cli.main(["bench", "onnx", str(out), "--calls", "300", "--out", str(res)], modules=("study.bench",)) == 0
    text = capsys.readouterr().out
    m = re.search(r"one policy step on 1 CPU thread\(s\): median ([0-9.]+) ms", text)
    assert m, text
    r = json.loads(res.read_text())
    assert r["threads"] == 1 and r["calls"] == 300 and r["median_ms"] == pytest.approx(float(m.group(1)), abs=1e-3)
    assert 0.0 < r["median_ms"] <= r["p99_ms"] <= r["max_ms"] and r["median_ms"] < 20.0  # within a 50 Hz period
    assert cli.main(["bench", "onnx"], modules=("study.bench",)) == 2
    assert "name the ONNX policy file" in capsys.readouterr().err


def test_eval_onnx_gives_the_jax_metrics(tmp_path, monkeypatch, capsys):
    """`study eval --onnx` on toy_a's held-out sets rolls out in MuJoCo with onnxruntime acting (evaluate's
    ``policy_fn``) and gives the JAX policy's metrics: the same successes and failure frames, errors within
    float noise. The export ran in the folder with a relative path, which the metadata keeps and the eval,
    run there, follows to the policy file."""
    monkeypatch.chdir(tmp_path)
    cell = _cell("mlp", "scratch")
    _policy(tmp_path / "policy_0.eqx", cell, out_gain=100.0)  # actions that move the joints
    meta = onnx_export.export("policy_0.eqx", "p.onnx")
    assert meta["policy_file"] == "policy_0.eqx"  # as given, not this machine's absolute path
    kw = dict(robot="toy_a", sets=("static",), window_s=0.2, max_clips=3)
    want = evaluate.evaluate_policy(tmp_path / "policy_0.eqx", backend="mujoco", **kw)
    calls = []
    real_run = onnx_export.run
    monkeypatch.setattr(onnx_export, "run", lambda s, o: calls.append(o.shape) or real_run(s, o))
    out = tmp_path / "eval.json"
    rc = cli.main(["eval", "--onnx", "p.onnx", "--robot", "toy_a", "--sets", "static",
                   "--window-s", "0.2", "--max-clips", "3", "--out", str(out)], modules=("study.evaluation.cli",))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "policy run by onnxruntime from" in text and calls  # the ONNX policy acted
    assert {shape[1] for shape in calls} == {onnx_export.metadata("p.onnx")["observation"]["size"]}
    got = json.loads(out.read_text())
    assert len(got) == len(want) == 1
    g, w = got[0], want[0]
    assert g["n_clips"] == w["n_clips"] and g["n_windows"] == w["n_windows"] > 0
    for k in ("success_rate", "success_rate_release", "window_success_rate", "window_success_rate_release"):
        assert g[k] == w[k], k
    assert [c["failure_frame"] for c in g["clips"]] == [c["failure_frame"] for c in w["clips"]]
    assert [c["failure_frame"] for c in g["windows"]] == [c["failure_frame"] for c in w["windows"]]
    for k in ("mpjpe_mm", "window_mpjpe_mm", "base_pos_err_cm", "base_ori_err_deg"):
        assert g[k] == pytest.approx(w[k], rel=1e-3, abs=1e-3), k
    with pytest.raises(ValueError, match=r"p\.onnx: an ONNX policy is evaluated with --backend mujoco, not 'mjx'"):
        evaluate.evaluate_onnx(tmp_path / "p.onnx", backend="mjx", **kw)


def test_policy_fn_hook(lora_file, tmp_path):
    """evaluate's ``policy_fn`` hook: refused with the MJX backend and when not callable (one-line errors,
    before anything is built), and its output checked: a pair (action, joint_pos_target) of (E, N) each."""
    _, path = lora_file
    fn = lambda obs: (None, None)  # noqa: E731
    with pytest.raises(ValueError, match=r"^policy_fn runs with backend 'mujoco' only"):
        evaluate.evaluate_policy(path, backend="mjx", policy_fn=fn)
    with pytest.raises(ValueError, match=r"^policy_fn runs with backend 'mujoco' only"):
        evaluate.evaluate_sets(path, [], backend="mjx", policy_fn=fn)
    with pytest.raises(TypeError, match="policy_fn must be callable"):
        evaluate.evaluate_sets(path, [], policy_fn="not a function")
    ev = object.__new__(evaluate.Evaluator)  # only the output check, no compiled rollout
    ev.robot = robots.load("toy_b")
    obs = {"joint_pos": np.zeros((3, 2, 20), np.float32)}
    ev.policy_fn = lambda o: (np.zeros((3, 20)), np.ones((3, 20)))
    a, q = ev._call_policy_fn(obs)
    assert a.dtype == q.dtype == jnp.float32 and a.shape == q.shape == (3, 20) and float(q[0, 0]) == 1.0
    ev.policy_fn = lambda o: np.zeros((3, 20))
    with pytest.raises(ValueError, match=r"policy_fn returned ndarray; expected \(action, joint_pos_target\)"):
        ev._call_policy_fn(obs)
    ev.policy_fn = lambda o: (np.zeros((3, 19)), np.zeros((3, 20)))
    with pytest.raises(ValueError, match=r"expected \(3, 20\) each"):
        ev._call_policy_fn(obs)

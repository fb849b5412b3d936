"""``study bench train --profile``: the split of one training iteration into its parts."""

from __future__ import annotations

import json

import pytest

from study import bench, cli

# Timing tolerances of the profile test (never on speed, only on the split's consistency): a part
# may fall below zero by its programs' spread over the reps plus 5 % of the step; the four parts
# sum to the step within the spread of the programs involved plus 30 % of the step (the rest of
# the step, and what running rollout and update in one program overlaps).
NEG_TOL, SUM_TOL = 0.05, 0.30
PART_PROGRAMS = {"physics": ("physics",), "obs_ref_reward": ("env_steps", "physics"),
                 "policy_forward": ("rollout", "env_steps"), "ppo_update": ("update",)}


@pytest.mark.slow
def test_bench_train_profile_writes_the_four_parts(tmp_path, capsys):
    out = tmp_path / "train.json"
    # with the resets of ended episodes only (Env.reset_done), which its env-steps program shares with the rollout
    rc = cli.main(["bench", "train", "--robot", "toy_a", "--batches", "8", "--num-steps", "4", "--obs", "short",
                   "--iters", "1", "--k-cells", "1", "--profile", "--reps", "3", "--resets", "chunked",
                   "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "profile toy_a/mlp E=8 obs=short resets=chunked: iteration" in printed
    assert "differences of compiled programs" in printed
    row = json.loads(out.read_text())["rows"][0]
    assert row["resets"] == "chunked"
    p = row["profile"]
    assert p["method"] == bench.PROFILE_METHOD and p["reps"] == 3
    assert list(p["parts_s"]) == list(bench.PARTS) and list(p["shares"]) == list(bench.PARTS)
    assert all(len(v) == 3 for v in p["program_times_s"].values())
    step, parts, noise = p["iteration_s"], p["parts_s"], p["program_noise_s"]
    assert step == min(p["program_times_s"]["step"]) > 0
    for k in bench.PARTS:
        assert parts[k] >= -(sum(noise[n] for n in PART_PROGRAMS[k]) + NEG_TOL * step), (k, p)
        assert p["shares"][k] == pytest.approx(parts[k] / step)
    spread = sum(noise[n] for n in ("step", "rollout", "update"))
    assert abs(sum(parts.values()) - step) <= spread + SUM_TOL * step, p
    assert p["rest_s"] == pytest.approx(step - sum(parts.values()))
    # each program holds the next one's work: the step the rollout and the update, the rollout the
    # env steps, the env steps the physics (the lowered programs, before XLA's optimizations)
    chars = {**p["lowered_chars"], **row["lowered_chars"]}
    assert chars["step"] > chars["rollout"] > chars["env_steps"] > chars["physics"] > 0
    assert chars["step"] > chars["update"] > 0 and chars["init"] > 0


def test_bench_train_refuses_an_unknown_reset_mode():
    with pytest.raises(SystemExit):
        cli.main(["bench", "train", "--resets", "sometimes"])
    with pytest.raises(ValueError, match="resets 'sometimes'; valid: step, chunked, both"):
        bench.bench_train("toy_a", batches=(8,), resets="sometimes")

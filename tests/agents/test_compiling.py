"""Compiled training: chunks count every member once, "auto" decides, a machine that cannot compile
trains eagerly after one notice (compiled and chunked numbers against the reference: tests/agents/test_dqn_backends.py)."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from snnsweep.agents.dqn import (
    AUTO_COMPILE_MEMBER_EPISODES,
    DQNPopulation,
    DQNSettings,
    member_chunks,
)
from snnsweep.agents.td3 import AUTO_COMPILE_MEMBER_STEPS, TD3Member, TD3Population, TD3Settings
from snnsweep.errors import UserError
from snnsweep.spec import find_spec, load_spec, parse_spec
from snnsweep.sweep.grid import expand
from snnsweep.sweep.populations import split_populations
from support.cli import run_cli
from support.dqn_inputs import graded_members

MEMBERS = graded_members(5)


@pytest.mark.parametrize("count,size,pad", [(5, 2, False), (5, 2, True), (3, 4, True), (7, 7, True), (4, 0, True)])
def test_member_chunks_count_every_member_once(count, size, pad):
    chunks = member_chunks(count, size, pad)
    weight_per_row = torch.zeros(count)
    for rows, weight in chunks:
        assert rows.shape == weight.shape
        if pad and size:  # one shape for every call while the population fills a chunk; else just the members
            assert rows.numel() == (size if count >= size else count)
        assert rows.max() < count
        weight_per_row.index_add_(0, rows, weight)
    assert weight_per_row.tolist() == [1.0] * count


def test_auto_compiles_only_populations_that_train_long():
    short = DQNPopulation(DQNSettings(episodes=10), MEMBERS[:2])
    assert short.work.compiled is False
    forced_off = DQNPopulation(DQNSettings(episodes=AUTO_COMPILE_MEMBER_EPISODES, compile=False), MEMBERS[:1])
    assert forced_off.work.compiled is False
    long = DQNPopulation(DQNSettings(episodes=AUTO_COMPILE_MEMBER_EPISODES // 2, native_update=False), MEMBERS[:2])
    assert long.work.compiled is True  # built, not yet run: compiling happens at the first call
    native = DQNPopulation(DQNSettings(episodes=AUTO_COMPILE_MEMBER_EPISODES // 2), MEMBERS[:2])
    assert native.backends.update.name == "native" and native.work.compiled is False  # nothing left to compile
    with pytest.raises(ValueError, match="compile must be"):
        DQNSettings(compile="yes").validate()
    with pytest.raises(ValueError, match="compile must be"):
        DQNSettings(compile=1).validate()


def test_no_cxx_compiler_trains_eagerly_after_one_notice(tmp_path):
    """A machine without a working C++ compiler: one notice line, eager training, a completed member."""
    script = textwrap.dedent("""
        import torch._inductor.config as config
        config.cpp.cxx = ("/nonexistent/c++",)
        from snnsweep.agents.dqn import DQNMember, DQNSettings, train_population
        from snnsweep.snn import Membrane
        (r,) = train_population(DQNSettings(episodes=3, compile=True, native_update=False),
                                [DQNMember(Membrane(0.5, 0.5, 0.2), 0)])
        print("RESULT", r.status, r.extra["compiled"], len(r.episode_returns))
    """)
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "RESULT completed False 3" in proc.stdout
    notices = [line for line in proc.stderr.splitlines() if line.startswith("notice:")]
    assert len(notices) == 1 and "training eagerly" in notices[0] and "C++ compiler" in notices[0], proc.stderr[-2000:]


def test_execution_compile_is_validated_and_not_part_of_the_sweep_identity():
    path = find_spec("cartpole", "grid")
    text = path.read_text()
    base = load_spec(path, "smoke")
    off = parse_spec(text.replace("[execution]\n", "[execution]\ncompile = false\n", 1), str(path), "smoke")
    assert base.execution.compile == "auto" and off.execution.compile is False
    assert off.spec_hash == base.spec_hash  # how it runs, not what it computes: a resume finds the same sweep
    plans = expand(off)
    pops = split_populations(off, plans, list(range(len(plans))), workers=1)
    assert pops and all(p.settings.compile is False for p in pops)
    with pytest.raises(UserError, match="execution.compile"):
        parse_spec(text.replace("[execution]\n", "[execution]\ncompile = \"sometimes\"\n", 1), str(path), "smoke")
    with pytest.raises(UserError, match=r"set it in \[execution\]"):
        parse_spec(text.replace("[agent]", "[agent]\ncompile = true\n#", 1), str(path), "smoke")


def test_td3_auto_compiles_only_populations_that_train_long():
    members = [TD3Member("ann", None, 0), TD3Member("snn-uniform", None, 1)]
    small = dict(env="pendulum", warmup_steps=10, eval_every=0, hidden=(8, 8))
    short = TD3Population(TD3Settings(steps=100, replay_size=100, **small), members)
    long = TD3Population(TD3Settings(steps=AUTO_COMPILE_MEMBER_STEPS // 2, replay_size=100, **small), members)
    off = TD3Population(TD3Settings(steps=AUTO_COMPILE_MEMBER_STEPS, replay_size=100, compile=False, **small), members)
    try:
        assert (short.compiled, long.compiled, off.compiled) == (False, True, False)  # long: built, compiles at its first update
    finally:
        for pop in (short, long, off):
            pop.close()
    with pytest.raises(UserError, match="compile must be"):
        TD3Settings(compile="yes")


@pytest.mark.slow
def test_td3_compiled_learning_equals_eager_learning():
    """Same seeds, both TD3 losses compiled against eager: every critic loss and the actors' weights
    agree to float tolerance over 60 updates (30 actor steps), for an ANN and both spiking variants. In
    float32: in bf16 inductor's fused kernels round differently from eager by up to a few percent per
    loss (bf16's learning is compared by benchmarks/compare_td3_backends.py --compare bf16)."""
    members = [TD3Member("ann", None, 0), TD3Member("snn-uniform", None, 1), TD3Member("snn-random", None, 2)]
    runs = {}
    for compile_ in (False, True):
        settings = TD3Settings(env="pendulum", steps=200, warmup_steps=100, eval_every=0, replay_size=200,
                               hidden=(32, 24), compile=compile_, matmul_dtype="float32")
        pop = TD3Population(settings, members)
        initial = {n: p.detach().clone() for n, p in pop.actor.named_parameters()}
        losses = []
        for _ in range(160):
            pop.step()
            losses.append(pop.last_critic_loss.clone())
        assert pop.compiled is compile_ and pop.critic_updates == 60
        final = {n: p.detach().clone() for n, p in pop.actor.named_parameters()}
        assert all(not torch.equal(final[n], initial[n]) for n in final if "weight" in n)  # the actors learned
        runs[compile_] = torch.stack(losses[101:]), final
        pop.close()
    (eager_losses, eager_actor), (compiled_losses, compiled_actor) = runs[False], runs[True]
    torch.testing.assert_close(compiled_losses, eager_losses, rtol=1e-4, atol=1e-6)
    for name, weight in eager_actor.items():
        torch.testing.assert_close(compiled_actor[name], weight, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compile_flag_reaches_the_workers_and_keeps_the_sweep(tmp_path):
    """`grid --compile` reaches the workers (stored per trial; the native kernels, the default here,
    leave nothing to compile and are built in the per-user cache, not under the sweep's folder); the same
    sweep without the flag is the same sweep."""
    from snnsweep.results import load_trials

    def grid(*flags: str) -> subprocess.CompletedProcess:
        env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"}  # the sweep picks the cache
        env["XDG_CACHE_HOME"] = str(tmp_path / "user-cache")
        return run_cli("grid", "cartpole", "--preset", "smoke", "--executor", "inline", *flags, folder=tmp_path,
                       timeout=600, cwd=tmp_path, env=env)

    first = grid("--compile")
    assert first.returncode == 0, first.stderr[-2000:]
    trials = load_trials(f"sqlite:///{tmp_path / 'r.db'}", "cartpole-grid-smoke")
    assert len(trials) == 4 and (trials["status"] == "completed").all()
    assert all(e["compile"] is True and e["update"] == "native" and e["compiled"] is False for e in trials["extra"])
    assert any((tmp_path / "user-cache" / "snnsweep" / "native").glob("spiking_td-*.so"))
    assert not (tmp_path / "st" / "compile-cache" / "native").exists()
    again = grid("--no-compile")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "(0 trained now)" in again.stdout  # a hash-free choice: the finished sweep is found, nothing retrains


@pytest.mark.slow
def test_population_size_flag_sizes_the_populations_and_keeps_the_sweep(tmp_path):
    """`--population-size` is how a sweep runs, not what it computes: each member of the smoke grid trains
    alone with 1, a resume with another size finds the same sweep, and 0 is one error line."""
    from snnsweep.results import load_trials

    def cli(*args: str) -> subprocess.CompletedProcess:
        return run_cli(*args, "--executor", "inline", folder=tmp_path, timeout=600, cwd=tmp_path)

    bad = cli("grid", "cartpole", "--preset", "smoke", "--population-size", "0")
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
        "error: --population-size 0 is out of range (allowed: an integer from 1 to 2,147,483,647)"], bad.stderr
    assert not (tmp_path / "r.db").exists()  # refused before anything was written
    first = cli("grid", "cartpole", "--preset", "smoke", "--population-size", "1", "--no-compile")
    assert first.returncode == 0, first.stderr[-2000:]
    trials = load_trials(f"sqlite:///{tmp_path / 'r.db'}", "cartpole-grid-smoke")
    assert len(trials) == 4 and (trials["status"] == "completed").all()
    assert [e["population_size"] for e in trials["extra"]] == [1, 1, 1, 1]  # the spec's size is 2
    again = cli("resume", "cartpole-grid-smoke", "--population-size", "2")
    assert again.returncode == 0 and "(0 trained now)" in again.stdout, again.stderr[-2000:]

"""Scale-out of the Monte Carlo (`montecarlo.run(..., devices=)`, `hetero_h.scaleout`, the CLI's
`--devices` / `--processes`).

Layouts with several devices or processes need a JAX started for them (XLA flags, or
`jax.distributed`), so they run in subprocesses with a timeout (a hang fails fast); each
subprocess batches several checks. Results must not depend on the layout: equal counts and
failed indices, moments and samples equal to 1e-12 relative (the estimates may differ in the
last bits with the batch shape XLA compiles for).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from _scaleout_case import XP, X, est_flaky, est_ndlt, est_svd, run, same, summary
from jax.sharding import Mesh

from hetero_h import cli, scaleout
from hetero_h import montecarlo as mc

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


def _python(script: str, timeout: float, env=None, args=()) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(TESTS)]), **(env or {})}
    proc = subprocess.run([sys.executable, *args] if not script else [sys.executable, "-c", script, *args],
                          env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


# --------------------------------------------------------------------------------------------
# one device (this process)


class _FakeDevice:
    platform, id, process_index = "gpu", 99, 0


def test_device_arguments_are_refused_clearly():
    dev = jax.devices()[0]
    cases = [
        ([], ValueError, "at least one device"),
        (Mesh(np.asarray([dev]).reshape(1, 1), ("a", "b")), ValueError, "1-D mesh"),
        ([dev, _FakeDevice()], ValueError, "one platform, got cpu, gpu"),
        ([dev, dev], ValueError, "twice"),
        ([[dev]], ValueError, "flat sequence"),
        (["cpu:0"], TypeError, "JAX devices"),
        ("cpu", TypeError, "sequence of JAX devices"),
    ]
    for devices, err, msg in cases:
        with pytest.raises(err, match=msg):
            run(est_flaky, 4, devices)
    with pytest.raises(ValueError, match="one platform"):
        with mc.use_devices([dev, _FakeDevice()]):
            pass


def test_lapack_primitives_are_found_by_tracing():
    assert mc.lapack_primitives(est_ndlt, X, XP, mc.iid(1.0)) == []
    assert mc.lapack_primitives(est_svd, X, XP, mc.iid(1.0)) == ["svd"]
    solve = lambda x, xp: jax.numpy.linalg.solve(x.T @ x, xp[0])  # noqa: E731 - LU inside
    assert mc.lapack_primitives(solve, X, XP, mc.iid(1.0)) == ["lu", "triangular_solve"]


def test_one_device_mesh_equals_none():
    """The sharded route on one device (a list, a 1-D mesh, the default of `use_devices`)."""
    dev = jax.devices()[0]
    with pytest.warns(RuntimeWarning, match="non-finite"):
        ref = summary(run(est_flaky, 77, None, store_samples=True))
        got = [summary(run(est_flaky, 77, [dev], store_samples=True)),
               summary(run(est_flaky, 77, Mesh(np.asarray([dev]), ("trials",)), store_samples=True))]
        with mc.use_devices([dev]):
            got.append(summary(run(est_flaky, 77, store_samples=True)))
    assert 0 < ref["n_failed"] < 77
    for g in got:
        assert same(ref, g) == []
    # the CPU layout rule concerns several CPU devices of one process only
    assert run(est_svd, 3, [dev]).n == 3


def test_one_thread_pool_runs_on_every_cpu():
    """`start_cpu_backend_single_threaded` (conftest): XLA's CPU pool has one thread, and it is
    not left pinned to the CPU the backend started on."""
    pool = [int(t) for t in os.listdir("/proc/self/task")
            if Path(f"/proc/self/task/{t}/comm").read_text().startswith("tf_XLAEigen")]
    assert len(pool) == 1
    assert os.sched_getaffinity(pool[0]) == os.sched_getaffinity(0)


def test_device_options():
    assert scaleout.devices_arg("all") == "all" and scaleout.devices_arg("3") == 3
    for bad in ("0", "-1", "two", None):
        with pytest.raises(ValueError, match="'all' or a positive integer"):
            scaleout.devices_arg(bad)
    assert scaleout.select_devices("all") == jax.devices() == scaleout.select_devices(1)
    with pytest.raises(ValueError, match="only 1 cpu device"):
        scaleout.select_devices(2)
    args = cli.build_parser().parse_args(["reproduce", "--devices", "all", "--processes", "2"])
    assert (args.devices, args.processes) == ("all", 2)
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["experiment", "demo", "--devices", "0"])
    assert scaleout._strip(["a", "--processes", "2", "--processes=3", "b"], "--processes") == ["a", "b"]


# --------------------------------------------------------------------------------------------
# two CPU devices in one process (subprocess)

TWO_DEVICES = textwrap.dedent("""
    import os, sys, warnings
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_enable_x64", True)
    from jax.sharding import Mesh
    import numpy as np
    from _scaleout_case import H_VEC, dump, est_flaky, est_ndlt, est_svd, run, summary
    from hetero_h import montecarlo as mc
    warnings.simplefilter("ignore", RuntimeWarning)
    devs = jax.devices()
    assert len(devs) == 2, devs
    out, ck = {}, sys.argv[1]
    for name, est, trials, kw in [
        ("ndlt_301", est_ndlt, 301, dict(reference=H_VEC, store_samples=True)),
        ("flaky_301", est_flaky, 301, dict(store_samples=True)),
        ("flaky_1", est_flaky, 1, dict(key=jax.random.key(0))),
        ("flaky_5_chunk2", est_flaky, 5, dict(chunk_size=2, store_samples=True)),
    ]:
        out[name] = [summary(run(est, trials, None, **kw)), summary(run(est, trials, devs, **kw))]
    out["flaky_301"].append(summary(run(est_flaky, 301, Mesh(np.asarray(devs), ("x",)), store_samples=True)))
    with mc.use_devices(devs):
        out["flaky_301"].append(summary(run(est_flaky, 301, store_samples=True)))
    # checkpoints: begun on one device, resumed on two, and the other way round
    part = run(est_flaky, 301, None, checkpoint=ck + "a.npz", max_chunks=2)
    out["resume_1_to_2"] = [summary(part), summary(run(est_flaky, 301, devs, checkpoint=ck + "a.npz"))]
    part = run(est_flaky, 301, devs, checkpoint=ck + "b.npz", max_chunks=1)  # 2 x 64 trials
    out["resume_2_to_1"] = [summary(part), summary(run(est_flaky, 301, None, checkpoint=ck + "b.npz"))]
    errors = []
    for kw in (dict(devices=devs), dict()):
        try:
            with mc.use_devices(devs):
                run(est_svd, 4, **kw)
        except ValueError as err:
            errors.append(str(err))
    out["errors"] = errors
    dump(ck + "out.json", **out)
""")


def test_two_cpu_devices_equal_one(tmp_path):
    _python(TWO_DEVICES, timeout=300, args=[str(tmp_path / "ck_")])
    out = json.loads((tmp_path / "ck_out.json").read_text())
    for name in ("ndlt_301", "flaky_301", "flaky_1", "flaky_5_chunk2"):
        ref, *others = out[name]
        for g in others:
            assert same(ref, g) == [], name
    assert out["ndlt_301"][0]["n"] == 301
    flaky = out["flaky_301"][0]
    assert 0 < flaky["n_failed"] < 301 and flaky["n"] + flaky["n_failed"] == 301
    assert out["flaky_1"][0]["trials"] == 1
    full = out["flaky_301"][0]
    for name, done in (("resume_1_to_2", 2 * 64), ("resume_2_to_1", 2 * 64)):
        part, resumed = out[name]
        assert not part["complete"] and part["trials"] == done
        assert same(full, resumed) == [], name
    assert len(out["errors"]) == 2
    for msg in out["errors"]:
        assert "batched LAPACK (svd)" in msg and "--processes N" in msg


# --------------------------------------------------------------------------------------------
# two processes under jax.distributed, launched by the CLI (subprocess)

TINY = textwrap.dedent('''
    """Scale-out test experiment: one checkpointed Monte Carlo, its result written per process."""
    import os
    from pathlib import Path

    NAME = "tiny"


    def _pool():
        """The CPUs of each thread of XLA's CPU pool."""
        return [sorted(os.sched_getaffinity(int(t))) for t in os.listdir("/proc/self/task")
                if Path(f"/proc/self/task/{t}/comm").read_text().startswith("tf_XLAEigen")]


    def main(out_dir, quick=False):
        import jax
        from _scaleout_case import dump, est_flaky, run, summary
        from hetero_h import experiment as ex

        out_dir = ex.start(out_dir)
        ck = ex.checkpoint_dir(out_dir, "quick") / "flaky.npz"
        r = run(est_flaky, 301, checkpoint=ck, store_samples=True)
        # without a checkpoint: two rounds (64 + 64, then 12 + 11 chunks of 2), one chunk
        # (process 1 idle)
        more = [summary(run(est_flaky, 301, chunk_size=2)), summary(run(est_flaky, 2, chunk_size=2))]
        dump(Path(os.environ["SCALEOUT_OUT"]) / f"p{jax.process_index()}.json", result=summary(r), more=more,
             processes=jax.process_count(), devices=len(jax.devices()), pool=_pool(),
             out_dir=str(out_dir))
        return ex.finish(NAME, out_dir, {}, 0, {"n": r.n}, [ex.ClaimRow("runs", str(r.n), True)])
''')


def test_two_processes_equal_one(tmp_path):
    exps, out, res = tmp_path / "exps", tmp_path / "out", tmp_path / "res"
    (exps / "tiny").mkdir(parents=True)
    (exps / "tiny" / "run.py").write_text(TINY)
    res.mkdir()
    with pytest.warns(RuntimeWarning, match="non-finite"):
        ref = summary(run(est_flaky, 301, store_samples=True))
        more = [summary(run(est_flaky, 301, chunk_size=2)), summary(run(est_flaky, 2, chunk_size=2))]
        ck = out / "tiny" / "checkpoints" / "quick" / "flaky.npz"
        ck.parent.mkdir(parents=True)
        run(est_flaky, 301, checkpoint=ck, store_samples=True, max_chunks=2)  # resumed by both
    env = {"HETERO_H_EXPERIMENTS": str(exps), "SCALEOUT_OUT": str(res)}
    _python("", timeout=240, env=env,
            args=["-m", "hetero_h", "experiment", "tiny", "--out", str(out), "--processes", "2"])
    got = [json.loads((res / f"p{i}.json").read_text()) for i in (0, 1)]
    for g in got:
        assert (g["processes"], g["devices"]) == (2, 2)
        assert same(ref, g["result"]) == []
        assert [same(a, b) for a, b in zip(more, g["more"], strict=True)] == [[], []]
    assert Path(got[0]["out_dir"]) == out / "tiny" and Path(got[1]["out_dir"]) != out / "tiny"
    with np.load(ck) as z:  # process 0 finished the checkpoint it resumed from
        assert int(z["trials_done"]) == 301 and int(z["n"]) == ref["n"]
    assert (out / "tiny" / "report.md").exists()
    for g in got:  # one-thread pools, free to run on every CPU of the process
        assert g["pool"] == [sorted(os.sched_getaffinity(0))]


def test_launch_reports_a_failing_process(tmp_path, capfd):
    rc = scaleout.launch(["experiment", "no_such_experiment", "--out", str(tmp_path)], 2)
    assert rc == 2
    assert "no experiment named 'no_such_experiment'" in capfd.readouterr().err

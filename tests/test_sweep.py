"""``mtled sweep``: serial and on a local Dask cluster (loopback only), failures, a killed worker, resume, Monte
Carlo draws and the summary's per-voxel moments."""
import csv
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from tests.phantoms import ellipsoid_case
from tests.runner import mtled, mtled_env

GRID = ("--vary", "materials.tumour.E=3000,12000", "--vary", "materials.parenchyma.E=2000,3000")
FAST = ("--set", "solver.tolerance=0.05")


def _rows(folder):
    with open(folder / "sweep.csv", newline="") as f:
        return list(csv.DictReader(f))


def _nodal(folder, run_id):
    with h5py.File(folder / run_id / "result.h5") as f:
        return f["nodes/displacement"][()], f["field/displacement"][()]


@pytest.mark.slow
def test_a_local_cluster_of_two_workers_gives_the_serial_sweep(tiny):
    """The same table and bitwise the same displacements, whichever process ran each run and in which order."""
    serial, dask = tiny / "serial", tiny / "dask"
    p = mtled("sweep", str(tiny / "case.toml"), *GRID, *FAST, "--out", str(serial), "--quiet")
    assert p.returncode == 0, p.stderr
    p = mtled("sweep", str(tiny / "case.toml"), *GRID, *FAST, "--out", str(dask), "--quiet", "--workers", "2")
    assert p.returncode == 0, p.stderr
    rows = _rows(serial)
    assert len(rows) == 4 and all(r["status"] == "converged" and r["error"] == "" for r in rows)
    assert _rows(dask) == rows
    for r in rows:
        for a, b in zip(_nodal(serial, r["run"]), _nodal(dask, r["run"])):
            np.testing.assert_array_equal(a, b)
    # the tumour's stiffness moves the prediction, but little: displacement loading (the paper's argument)
    peaks = [float(r["peak_displacement_mm"]) for r in rows]
    assert max(peaks) - min(peaks) < 0.02 * max(peaks)


_LONG_SUMS = """
import hashlib
import numpy as np
from fuzzy_mtled.preprocessing.fcm import fuzzy_c_means
from fuzzy_mtled.taichi_kernels.relaxation import lanczos_largest, ritz_lowest
x = np.concatenate([np.random.default_rng(k).normal(c, 0.05, 150_000) for k, c in enumerate((0.2, 0.5, 0.8))])
r = fuzzy_c_means(x, np.array([[0.25], [0.45], [0.75]]))
rng = np.random.default_rng(1)
n = 300_000
k = rng.uniform(1.0, 2.0, n)
mass = rng.uniform(0.5, 1.0, n)
lam, res = lanczos_largest(lambda v: k * v, mass, iterations=8)
us = [rng.standard_normal((n // 3, 3)) for _ in range(6)]
fs = [-u * k.reshape(-1, 3) for u in us]
low = ritz_lowest(us, fs, mass[: n // 3], np.ones(n // 3, bool), 1e9)
from fuzzy_mtled.taichi_kernels.system import ebc_inverse
B = rng.standard_normal((600, 600))
inv = ebc_inverse(B + B.T + 100.0 * np.eye(600))  # built without BLAS; np.linalg.inv of it differs by thread count
print(hashlib.sha256(inv.tobytes()).hexdigest(), hashlib.sha256(r.memberships.tobytes() + r.centroids.tobytes()).hexdigest(), repr(lam), repr(res), repr(low))
"""


def test_long_sums_do_not_depend_on_the_blas_thread_count():
    """Dask starts its workers with one BLAS thread (OPENBLAS_NUM_THREADS=1 and the like); the serial sweep runs
    with the machine's count. The sums over every voxel or degree of freedom (FCM's weighted centroids, the
    relaxation's Lanczos and Ritz estimates) and the essential BCs' inverse must not depend on it: a BLAS product splits a long inner dimension
    by thread count, and the 3D demo differed in the last bits from its second step."""
    out = set()
    for n in ("1", "2"):
        env = mtled_env(OPENBLAS_NUM_THREADS=n, OMP_NUM_THREADS=n, MKL_NUM_THREADS=n)
        p = subprocess.run([sys.executable, "-c", _LONG_SUMS], capture_output=True, text=True, env=env, timeout=120)
        assert p.returncode == 0, p.stderr
        out.add(p.stdout.strip())
    assert len(out) == 1, out


def _descends_from(pid, ancestor):
    """Whether process ``pid`` is a child, grandchild... of ``ancestor`` (Linux /proc)."""
    while pid > 1:
        try:
            with open(f"/proc/{pid}/stat") as f:
                pid = int(f.read().rsplit(")", 1)[1].split()[1])  # the field after the state: the parent's pid
        except OSError:
            return False
        if pid == ancestor:
            return True
    return False


@pytest.mark.slow
def test_a_worker_killed_mid_run_does_not_stop_the_sweep(tiny):
    """SIGKILL to the worker process that holds a run's folder (its lock names the pid) while it solves: Dask
    runs that run again on a worker, and the sweep completes with every run converged."""
    out = tiny / "killed"
    args = [sys.executable, "-m", "fuzzy_mtled.app", "sweep", str(tiny / "case.toml"), "--vary",
            "materials.tumour.E=3000,4000,5000,6000,7000,8000", "--set", "solver.tolerance=0.002",
            "--set", "discretisation.node_spacing=3.0", "--set", "discretisation.cell_size=2.0", "--out", str(out), "--quiet", "--workers", "2"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=mtled_env())
    killed = None
    try:
        deadline = time.time() + 240
        while killed is None and time.time() < deadline and p.poll() is None:
            for lock in out.glob("run*/.mtled.lock"):
                try:
                    pid = int(lock.read_text().strip() or 0)
                except (OSError, ValueError):
                    continue
                if pid and _descends_from(pid, p.pid):  # a worker, not the sweep's own process
                    os.kill(pid, signal.SIGKILL)
                    killed = (lock.parent.name, pid)
                    break
            time.sleep(0.01)
        stdout, stderr = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert killed is not None, "no worker was caught running"
    assert p.returncode == 0, stderr
    rows = _rows(out)
    assert len(rows) == 6 and all(r["status"] == "converged" for r in rows), rows
    assert (out / killed[0] / "result.h5").exists() and not (out / killed[0] / ".mtled.lock").exists()


@pytest.mark.slow
def test_a_failing_run_is_recorded_and_the_rest_complete(tiny):
    """A run that cannot converge in its step limit: its row says why, the other runs' results are all there,
    the summary is over the converged runs only, and the sweep ends with exit 1 naming the run."""
    out = tiny / "failing"
    p = mtled("sweep", str(tiny / "case.toml"), "--vary", "solver.max_steps=4000,230,3000", *FAST, "--out", str(out))
    assert p.returncode == 1
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "1 of 3 runs" in err[0] and "run001 (failed: did not converge within max_steps = 230" in err[0], p.stderr
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["converged", "failed", "converged"]
    assert "did not converge within max_steps = 230" in rows[1]["error"] and rows[1]["peak_displacement_mm"] == "nan"
    assert (out / "run000" / "result.h5").exists() and (out / "run002" / "result.h5").exists()
    assert not (out / "run001").exists()
    with h5py.File(out / "summary.h5") as f:
        assert f.attrs["converged_runs"] == 2
        assert f["runs/converged"][()].tolist() == [True, False, True]


@pytest.mark.slow
def test_a_rerun_skips_the_runs_already_complete(tiny):
    """Resume: the same sweep again into the same folder runs only what is missing (a deleted result, a new
    value), leaves finished runs' files untouched, and writes the table a fresh sweep would."""
    out = tiny / "resume"
    vary = ("--vary", "materials.tumour.E=3000,6000")
    p = mtled("sweep", str(tiny / "case.toml"), *vary, *FAST, "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    kept = out / "run000" / "result.h5"
    stamp = (kept.stat().st_mtime_ns, kept.read_bytes())
    (out / "run001" / "result.h5").unlink()
    p = mtled("sweep", str(tiny / "case.toml"), "--vary", "materials.tumour.E=3000,6000,9000", *FAST, "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "1 of 3 runs already complete" in p.stderr
    ran = [ln.split(":")[0] for ln in p.stderr.splitlines() if ln.startswith("run")]
    assert ran == ["run001", "run002"], p.stderr
    assert (kept.stat().st_mtime_ns, kept.read_bytes()) == stamp
    fresh = tiny / "resume-fresh"
    p = mtled("sweep", str(tiny / "case.toml"), "--vary", "materials.tumour.E=3000,6000,9000", *FAST, "--out", str(fresh), "--quiet")
    assert p.returncode == 0, p.stderr
    assert _rows(out) == _rows(fresh)
    # another case (a changed --set) is another run: nothing is skipped
    p = mtled("sweep", str(tiny / "case.toml"), *vary, "--set", "solver.tolerance=0.04", "--out", str(out))
    assert p.returncode == 0 and "already complete" not in p.stderr, p.stderr


def test_monte_carlo_draws_are_reproducible_with_the_seed_and_follow_their_distributions(tiny):
    from fuzzy_mtled.app.sweep import parse_sample, plan

    case = str(tiny / "case.toml")
    args = dict(sample=["materials.tumour.E=lognormal:6000:0.3", "materials.parenchyma.nu=uniform:0.45:0.49"], samples=5)
    a, b, c = plan(case, seed=7, **args), plan(case, seed=7, **args), plan(case, seed=8, **args)
    assert a == b and [r.values for r in a] != [r.values for r in c]
    assert len(a) == 5 and all("tumour" in r.text for r in a)
    # the drawn values are what the runs' resolved cases hold
    import tomllib

    for r in a:
        resolved = tomllib.loads(r.text)
        assert resolved["materials"]["tumour"]["E"] == float(dict(r.values)["materials.tumour.E"])
    rng = np.random.default_rng(0)
    (_, logn), (_, uni) = parse_sample(args["sample"])
    x = logn.draw(rng, 20000)
    np.testing.assert_allclose(np.median(x), 6000.0, rtol=0.02)  # the median, not the mean
    np.testing.assert_allclose(np.std(np.log(x)), 0.3, rtol=0.03)
    y = uni.draw(rng, 20000)
    assert 0.45 <= y.min() and y.max() < 0.49


@pytest.mark.slow
def test_the_summary_is_numpy_s_mean_and_std_over_the_run_files(tiny):
    out = tiny / "mc"
    p = mtled("sweep", str(tiny / "case.toml"), "--sample", "materials.tumour.E=lognormal:6000:0.5",
              "--sample", "materials.parenchyma.nu=uniform:0.45:0.49", "--samples", "4", "--seed", "3", *FAST,
              "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    rows = _rows(out)
    fields = np.stack([_nodal(out, r["run"])[1] for r in rows])
    mags = np.linalg.norm(fields, axis=-1)
    with h5py.File(out / "summary.h5") as f:
        assert f.attrs["converged_runs"] == 4
        for name, ref in (("displacement/mean", fields.mean(axis=0)), ("displacement/std", fields.std(axis=0)),
                          ("magnitude/mean", mags.mean(axis=0)), ("magnitude/std", mags.std(axis=0))):
            got = f[name][()]
            np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
            np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12, equal_nan=True, err_msg=name)
        np.testing.assert_array_equal(f["runs/peak_displacement_mm"][()], [float(r["peak_displacement_mm"]) for r in rows])
        np.testing.assert_array_equal(f["runs/parameters/materials.tumour.E"][()], [float(r["materials.tumour.E"]) for r in rows])
        assert np.nanmax(f["magnitude/std"][()]) > 0  # the draws do move the prediction
    _recording_has(out / "recording.rrd", [f"/sweep/{r['run']}/image/displacement_magnitude" for r in rows]
                   + ["/sweep/summary/magnitude_std", "/sweep/summary/peak_displacement_mm"])


def _recording_has(path, entities):
    import rerun as rr

    found = set()
    for c in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        found.add(str(c.entity_path))
    missing = [e for e in entities if e not in found]
    assert not missing, (missing, sorted(found)[:20])


@pytest.mark.slow
def test_a_3d_sweep_writes_each_run_and_the_summary_as_nifti(tmp_path):
    import nibabel as nib

    n, affine = ellipsoid_case(tmp_path)
    out = tmp_path / "out"
    p = mtled("sweep", str(tmp_path / "case.toml"), "--vary", "materials.ventricles.E=10,30", "--vary", "loading.depth=1.5,2.0",
              "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    rows = _rows(out)
    assert len(rows) == 4 and all(r["status"] == "converged" for r in rows)
    for r in rows:
        assert (out / r["run"] / "displacement.nii.gz").exists() and (out / r["run"] / "model.vtu").exists()
    std = nib.load(str(out / "summary_magnitude_std.nii.gz"))
    np.testing.assert_allclose(std.affine, affine)
    with h5py.File(out / "summary.h5") as f:
        np.testing.assert_allclose(np.asarray(std.dataobj), np.nan_to_num(f["magnitude/std"][()]).astype(np.float32))
    # the depth dominates the spread: the two depths differ by 0.5 mm at the craniotomy's centre
    assert 0.15 < float(np.asarray(std.dataobj).max()) <= 0.3
    _recording_has(out / "recording.rrd", ["/sweep/run003/model/nodes", "/sweep/summary/magnitude_mean"])


@pytest.mark.parametrize("args, message", [
    (("--sample", "materials.tumour.E=gamma:1:2", "--samples", "3"), "unknown distribution 'gamma'"),
    (("--sample", "materials.tumour.E=uniform:5:1", "--samples", "3"), "uniform needs a < b"),
    (("--sample", "materials.tumour.E=lognormal:6000", "--samples", "3"), "expected lognormal:median:sigma"),
    (("--sample", "materials.tumour.E=normal:6000:0.3"), "--sample needs --samples N"),
    (("--vary", "materials.tumour.E=1,2", "--sample", "materials.tumour.E=uniform:1:2", "--samples", "2"), "not both"),
    (("--vary", "materials.tumour.E=1,2", "--samples", "2"), "--samples goes with --sample"),
    ((), "nothing to sweep"),
    (("--vary", "materials.tumour.E=3000,-1"), "materials.tumour.E=-1"),
    (("--vary", "materials.tumour.E=3000", "--workers", "0"), "--workers 0: must be >= 1"),
])
def test_bad_sweep_arguments_are_refused_before_any_run(tiny, args, message):
    out = tiny / "bad"
    p = mtled("sweep", str(tiny / "case.toml"), *args, "--out", str(out))
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and err[0].startswith("error: ") and message in err[0], p.stderr
    assert not out.exists()


@pytest.mark.slow
def test_a_sweep_on_an_existing_dask_scheduler_gives_the_serial_sweep(tiny):
    """`--scheduler ADDR`: the runs go to a cluster this test started on loopback (one worker process), the
    same table as in this process; an address nobody serves is refused with exit 2 before any run."""
    from distributed import LocalCluster

    serial, remote = tiny / "serial-s", tiny / "remote"
    p = mtled("sweep", str(tiny / "case.toml"), "--vary", "materials.tumour.E=3000,9000", *FAST, "--out", str(serial), "--quiet")
    assert p.returncode == 0, p.stderr
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1") as cluster:
        p = mtled("sweep", str(tiny / "case.toml"), "--vary", "materials.tumour.E=3000,9000", *FAST, "--out", str(remote),
                  "--quiet", "--scheduler", cluster.scheduler_address)
    assert p.returncode == 0, p.stderr
    assert _rows(remote) == _rows(serial)
    before = {f.name: f.read_bytes() for f in remote.iterdir() if f.is_file()}
    p = mtled("sweep", str(tiny / "case.toml"), "--vary", "materials.tumour.E=3000,6000", *FAST, "--out", str(remote),
              "--scheduler", "tcp://127.0.0.1:9")
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and "--scheduler tcp://127.0.0.1:9: cannot connect" in err[0], p.stderr
    assert {f.name: f.read_bytes() for f in remote.iterdir() if f.is_file()} == before  # the earlier sweep's files kept


@pytest.mark.slow
def test_a_terminated_sweep_stops_its_workers_and_resumes(tiny):
    """SIGTERM to a Dask sweep while its workers run: exit 143 with one error line saying how to go on, no worker
    process left, and the same command then completes, running only what was not complete."""
    out = tiny / "terminated"
    args = [sys.executable, "-m", "fuzzy_mtled.app", "sweep", str(tiny / "case.toml"), "--vary",
            "materials.tumour.E=" + ",".join(str(e) for e in range(3000, 9000, 250)), "--set", "solver.tolerance=0.002",
            "--set", "discretisation.node_spacing=3.0", "--set", "discretisation.cell_size=2.0", "--out", str(out),
            "--quiet", "--workers", "2"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=mtled_env())
    workers = set()
    try:
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None and not (out / "run002" / "result.h5").exists():
            time.sleep(0.05)
        assert p.poll() is None, "the sweep ended before it could be stopped"
        workers = {int(lk.read_text() or 0) for lk in out.glob("run*/.mtled.lock")} - {0}
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert p.returncode == 143 and len(lines) == 1 and "the same command resumes" in lines[0], err
    time.sleep(2)
    assert not [w for w in workers if os.path.exists(f"/proc/{w}") and open(f"/proc/{w}/stat").read().split(")")[1].split()[0] != "Z"]
    done = {d.name for d in out.glob("run*") if (d / "result.h5").exists()}
    assert 3 <= len(done) < 24
    again = subprocess.run([a for a in args if a != "--quiet"], capture_output=True, text=True, env=mtled_env(), timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{len(done)} of 24 runs already complete" in again.stderr
    assert len(_rows(out)) == 24 and all(r["status"] == "converged" for r in _rows(out))

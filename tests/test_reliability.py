"""Reliability: every bad input or fault is one `error:` line with its exit status, no traceback, no result and
every input file unchanged; failed and interrupted solves keep their diagnostics and write no result; an output
folder is used by one run at a time; a full disk ends a run cleanly; same case, bitwise-same results."""
import gzip
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from fuzzy_mtled.app.cli import main
from tests.phantoms import brain_phantom
from tests.runner import CASE, mtled, mtled_env

CSV_OK = "x,y,ux,uy\n64.0,28.0,-2.0,0.0\n"


def _setup(tmp, case_edits=(), files=None):
    """Write the tiny case into ``tmp`` with edits [(old, new)] and extra files {name: bytes | str | .npy array},
    a value may be a function (image, mask) -> one of those."""
    img, mask, _ = brain_phantom(shape=(70, 56))
    np.save(tmp / "img.npy", img)
    text = CASE
    for old, new in case_edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    (tmp / "case.toml").write_text(text)
    for name, content in (files or {}).items():
        content = content(img, mask) if callable(content) else content
        if isinstance(content, (bytes, str)):
            (tmp / name).write_bytes(content.encode() if isinstance(content, str) else content)
        else:
            np.save(tmp / name, content)
    return tmp / "case.toml"


def _truncated_nifti(img, mask):
    import nibabel as nib

    raw = nib.Nifti1Image(img.astype(np.float32)[..., None], np.eye(4)).to_bytes()
    return gzip.compress(raw[: len(raw) // 2])


def _zero_spacing_nifti(img, mask):
    import nibabel as nib

    im = nib.Nifti1Image(img.astype(np.float32), np.eye(4))
    im.header.set_qform(None, code=0)
    im.header.set_sform(None, code=0)
    raw = bytearray(im.to_bytes())
    raw[84:88] = np.float32(0.0).tobytes()  # pixdim[2]: the second axis has zero spacing
    return gzip.compress(bytes(raw))


def _nifti_bytes(a, affine=None):
    import nibabel as nib

    return gzip.compress(nib.Nifti1Image(np.asarray(a, np.float32), np.eye(4) if affine is None else affine).to_bytes())


def _shifted_mask(img, mask):
    aff = np.eye(4)
    aff[:3, 3] = [5.0, 0.0, 0.0]
    return _nifti_bytes(mask, aff)


def _mask_h5(img, mask):
    """The mask as an HDF5 file's only dataset (bytes)."""
    import io

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f["mask"] = mask.astype(np.uint8)
    return buf.getvalue()


PATH = ('path = "img.npy"',)
SURFACE = ('type = "craniotomy"\ncentre = [64.0, 28.0]\nradius = 15.0\ndepth = 3.0', 'type = "surface-displacements"\npath = "u.csv"')
BAD_INPUTS = {
    # image files
    "image missing": ([(*PATH, 'path = "nothing.npy"')], {}, "nothing.npy: no such file"),
    "image unreadable": ([(*PATH, 'path = "junk.nii.gz"')], {"junk.nii.gz": b"not an image at all"}, "cannot read NIfTI"),
    "image truncated": ([(*PATH, 'path = "cut.nii.gz"')], {"cut.nii.gz": _truncated_nifti}, "cannot read NIfTI"),
    "image NRRD garbled": ([(*PATH, 'path = "junk.nrrd"')], {"junk.nrrd": b"NRRD0004\ntype: nonsense\n\n"}, "cannot read NRRD image"),
    "image non-finite": ([(*PATH, 'path = "nan.npy"')], {"nan.npy": lambda i, m: np.where(m & (np.arange(56) == 20), np.nan, i)}, "non-finite voxel"),
    "image 1D": ([(*PATH, 'path = "line.npy"')], {"line.npy": np.ones(50)}, "2D or 3D"),
    "image 4D": ([(*PATH, 'path = "vol4.npy"'), ("spacing = [1.0, 1.0]", "")], {"vol4.npy": np.ones((4, 4, 4, 4))}, "2D or 3D"),
    "spacing zero (case)": ([("spacing = [1.0, 1.0]", "spacing = [0.0, 1.0]")], {}, "spacing"),
    "spacing zero (NIfTI)": ([(*PATH, 'path = "flat.nii.gz"'), ("spacing = [1.0, 1.0]", "")], {"flat.nii.gz": _zero_spacing_nifti}, "spacing"),
    # masks
    "mask empty": ([(*PATH, 'path = "img.npy"\nmask = "m.npy"')], {"m.npy": np.zeros((70, 56))}, "mask is empty"),
    "mask shape": ([(*PATH, 'path = "img.npy"\nmask = "m.npy"')], {"m.npy": np.ones((60, 56))}, "does not match image shape"),
    "mask affine": (
        [(*PATH, 'path = "img.nii.gz"\nmask = "m.nii.gz"'), ("spacing = [1.0, 1.0]", "")],
        {"img.nii.gz": lambda i, m: _nifti_bytes(i), "m.nii.gz": _shifted_mask},
        "does not match the image's",
    ),
    # case files
    "TOML syntax": ([("[image]", "[image")], {}, "TOML syntax error"),
    "unknown key": ([("[solver]", "[solver]\nbogus = 1")], {}, "unknown key [solver] bogus"),
    "unknown section": ([("[solver]", "[solverr]")], {}, "unknown section [solverr]"),
    "wrong type": ([("node_spacing = 4.0", 'node_spacing = "fine"')], {}, "node_spacing: expected a number"),
    "E <= 0": ([("[solver]", "[materials]\ntumour = { E = -6000.0, nu = 0.49 }\n\n[solver]")], {}, "tumour.E = -6000.0: must be > 0"),
    "nu = 0.5": ([("[solver]", "[materials]\nparenchyma = { E = 3000.0, nu = 0.5 }\n\n[solver]")], {}, "nu = 0.5: must lie in (-1, 0.5)"),
    "spacing <= 0": ([("node_spacing = 4.0", "node_spacing = 0.0")], {}, "node_spacing = 0.0: must be > 0"),
    "spacing too coarse": ([("node_spacing = 4.0", "node_spacing = 60.0")], {}, "too coarse"),
    "refine unknown class": ([("node_spacing = 4.0", 'node_spacing = 4.0\nrefine_classes = ["csf"]')], {},
                             "refine_classes: 'csf' is not a class in"),
    "refine band <= 0": ([("node_spacing = 4.0", 'node_spacing = 4.0\nrefine_classes = ["ventricles"]\nrefine_band = 0.0')], {},
                         "refine_band = 0.0: must be > 0 mm"),
    "smoothing too wide": ([("node_spacing = 4.0", "node_spacing = 4.0\nsurface_smoothing = 3.0")], {},
                           "surface_smoothing = 3.0: must be between 0 and 2 voxels"),
    "init vs classes": ([("init = [0.5, 0.1, 0.9]", "init = [0.5, 0.1]")], {}, "init"),
    "init vs channels": ([("init = [0.5, 0.1, 0.9]", "init = [[0.5, 0.1], [0.1, 0.2], [0.9, 0.3]]")], {}, "init"),
    # loading
    "loading type": ([('type = "craniotomy"', 'type = "magic"')], {}, "type = 'magic'"),
    "craniotomy off the surface": ([("centre = [64.0, 28.0]", "centre = [500.0, 500.0]")], {}, "from the brain surface"),
    "csv header": ([SURFACE], {"u.csv": "x,y,dx,dy\n64,28,-2,0\n"}, "header"),
    "csv value": ([SURFACE], {"u.csv": "x,y,ux,uy\n64,28,-2,zero\n"}, "line 2: not a number"),
    "csv matches no node": ([SURFACE], {"u.csv": "x,y,ux,uy\n300,300,-2,0\n"}, "within match_distance"),
    "csv all zero": ([SURFACE], {"u.csv": "x,y,ux,uy\n64,28,0,0\n60,30,0.0,-0.0\n"}, "every listed displacement is zero"),
    "csv contradicts itself": ([SURFACE], {"u.csv": "x,y,ux,uy\n64,28,-2,0\n60,30,-1,0\n64.0,28.0,2,0\n"},
                               "lines 2 and 4 give the same point [64.0, 28.0] different displacements"),
    "craniotomy depth < 0": ([("depth = 3.0", "depth = -3.0")], {}, "depth = -3.0: must be > 0 mm"),
    "craniotomy depth 0": ([("depth = 3.0", "depth = 0.0")], {}, "depth = 0.0: must be > 0 mm"),
    # a boundary point 2.0 mm from the nearest surface node (4 mm nodes): a 1 mm craniotomy there loads none
    "craniotomy loads no node": ([("centre = [64.0, 28.0]", "centre = [59.54, 13.22]"), ("radius = 15.0", "radius = 1.0")], {},
                                 "loads no surface node"),
    # classification
    "no contrast in the mask": ([(*PATH, 'path = "flat.npy"')], {"flat.npy": lambda i, m: np.where(m, 0.5, 0.0)},
                                "no contrast inside the mask"),
    # an init that names the classes wrongly: FCM moves "tumour" to the parenchyma's intensity
    "classes swap": ([("init = [0.5, 0.1, 0.9]", "init = [0.45, 0.95, 0.7]")], {},
                     "class 'tumour' ended at 0.4921, nearer the init of 'parenchyma' (0.45) than its own (0.7)"),
    "fixed without init": ([("init = [0.5, 0.1, 0.9]", 'fixed = ["tumour"]')], {}, "a fixed class is held at its init"),
    "fixed unknown class": ([("init = [0.5, 0.1, 0.9]", 'init = [0.5, 0.1, 0.9]\nfixed = ["csf"]')], {}, "fixed: 'csf' is not a class"),
    "seed outside the brain": ([("init = [0.5, 0.1, 0.9]", "init = [0.5, 0.1, 0.9]\nseeds = { tumour = { centre = [500.0, 500.0], radius = 3.0 } }")],
                               {}, "seeds tumour: the seed region holds no voxel of the brain mask"),
    "seed shape": ([("init = [0.5, 0.1, 0.9]", "init = [0.5, 0.1, 0.9]\nseeds = { tumour = { radius = 3.0 } }")], {},
                   "seeds tumour: expected { centre = [...], radius = ... }"),
    # non-finite numbers (TOML spells them inf and nan)
    "tolerance inf": ([("max_steps = 4000", "max_steps = 4000\ntolerance = inf")], {}, "[solver] tolerance = inf: must be a finite number"),
    "E nan": ([("[solver]", "[materials]\ntumour = { E = nan, nu = 0.49 }\n\n[solver]")], {}, "[materials] tumour.E = nan: must be a finite"),
    "centre -inf": ([("centre = [64.0, 28.0]", "centre = [-inf, 28.0]")], {}, "centre = -inf: must be a finite number"),
    "spacing nan": ([("spacing = [1.0, 1.0]", "spacing = [nan, 1.0]")], {}, "spacing = nan: must be a finite number"),
    # solver settings
    "unknown arch": ([("[solver]", '[solver]\narch = "tpu"')], {}, "arch = 'tpu'"),
    "tolerance <= 0": ([("max_steps = 4000", "max_steps = 4000\ntolerance = 0.0")], {}, "tolerance = 0.0: must be > 0"),
    "max_steps too large": ([("max_steps = 4000", "max_steps = 100000000000")], {}, "max_steps = 100000000000: must be <= 10000000"),
    "ramp beyond max_steps": ([("max_steps = 4000", "max_steps = 4000\nramp_steps = 4000")], {}, "ramp_steps = 4000: must be below max_steps = 4000"),
    # output locations (checked before any work)
    "out is a file": ([], {"taken": "a file, not a folder"}, "exists and is not a folder", "taken"),
    "out under a file": ([], {"taken": "a file, not a folder"}, "taken is not a folder", "taken/out"),
    # an output's name is one of the inputs' in the output folder: refused, the input kept
    "out replaces the image": ([(*PATH, 'path = "warped.nii.gz"'), ("spacing = [1.0, 1.0]", "")],
                               {"warped.nii.gz": lambda i, m: _nifti_bytes(i)}, "the output warped.nii.gz would replace the input", "."),
    "out replaces the mask": ([(*PATH, 'path = "img.npy"\nmask = "result.h5"')], {"result.h5": _mask_h5},
                              "the output result.h5 would replace the input", "."),
    "out replaces the CSV": ([SURFACE, ('path = "u.csv"', 'path = "recording.rrd"')], {"recording.rrd": CSV_OK},
                             "the output recording.rrd would replace the input", "."),
}


def _files(folder):
    """{relative path: bytes} of every file under ``folder``."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_bad_input_table(tmp_path, capsys, name):
    edits, files, message, *where = BAD_INPUTS[name]
    case = _setup(tmp_path, edits, files)
    out = tmp_path / (where[0] if where else "out")
    before = _files(tmp_path)
    code = main(["run", str(case), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err
    assert "Traceback" not in err
    assert _files(tmp_path) == before  # every input byte for byte, nothing written, nothing left behind
    assert not (tmp_path / "out").exists()


def test_the_table_covers_forty_bad_inputs():
    assert len(BAD_INPUTS) >= 40


def test_bad_input_in_a_real_process_has_no_traceback_unless_debug(tmp_path):
    case = _setup(tmp_path, [("node_spacing = 4.0", "node_spacing = -1.0")])
    p = mtled("run", str(case), "--out", str(tmp_path / "out"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    p = mtled("--debug", "run", str(case), "--out", str(tmp_path / "out"))
    assert p.returncode == 2 and "Traceback" in p.stderr


def _recorded_steps(path):
    import rerun as rr

    rec = rr.chunk.RrdReader(str(path))
    chunks = rec.stream().filter(content="/convergence/max_displacement_change", is_static=False).to_chunks()
    return sorted(s for c in chunks for s in c.to_record_batch().column("step").to_pylist())


def _recorded_steps_so_far(path):
    """Steps in a recording another process is still writing: its last frame may be half-written, which the
    reader rejects ("payload exceeds file size"); that is "not yet", not a defect. The finished file is read
    strictly by `_recorded_steps`."""
    try:
        return _recorded_steps(path)
    except RuntimeError:
        return []


def test_non_convergence_is_exit_1_with_diagnostics_and_no_result(tmp_path, capsys, taichi_f64):
    case = _setup(tmp_path, [("max_steps = 4000", "max_steps = 60\nramp_steps = 20")])
    out = tmp_path / "out"
    code = main(["run", str(case), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "did not converge within max_steps = 60" in err[0], err
    assert not (out / "result.h5").exists()
    assert _recorded_steps(out / "recording.rrd") == list(range(60))  # the whole convergence curve is kept


def test_divergence_names_step_and_position(tmp_path, capsys, taichi_f64):
    # a 30 mm indentation of a 56 mm wide brain through a 6 mm hole folds the tissue over: J <= 0
    case = _setup(tmp_path, [("radius = 15.0", "radius = 6.0"), ("depth = 3.0", "depth = 30.0"), ("[solver]", "[solver]\nramp_steps = 10")])
    out = tmp_path / "out"
    code = main(["run", str(case), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err
    assert "diverged:" in err[0] and "by step" in err[0] and "x = [" in err[0], err
    assert not (out / "result.h5").exists()
    assert len(_recorded_steps(out / "recording.rrd")) > 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.slow
def test_a_run_killed_mid_solve_leaves_no_result_and_a_readable_recording(tmp_path, sig):
    # a run that cannot end by itself: converging needs a million consecutive steps below the tolerance, which
    # the step limit leaves no room for (a tight tolerance did not do: the small case relaxes to max |du| = 0
    # in 1650 steps, 0.75 s, and ended before the poll saw it)
    case = _setup(tmp_path, [("max_steps = 4000", "max_steps = 1000000\nconsecutive = 1000000")])
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.h5").write_text("a previous run's result")  # must not survive into the new run
    env = mtled_env()
    # as a run in the foreground: a shell starts background jobs with SIGINT ignored, and Python then keeps
    # ignoring it (no KeyboardInterrupt), so a test run from such a job would wait on a solver Ctrl-C cannot stop
    p = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "run", str(case), "--out", str(out), "--quiet"],
                         stderr=subprocess.PIPE, text=True, env=env, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    rec = out / "recording.rrd"
    try:
        deadline = time.time() + 120
        while time.time() < deadline and p.poll() is None:
            if rec.exists() and not (out / "result.h5").exists() and len(_recorded_steps_so_far(rec)) >= 25:
                break  # solving: old outputs cleaned, convergence being streamed
            time.sleep(0.2)
        assert p.poll() is None, "the run ended before it could be interrupted"
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:  # never leave a runaway solver behind
            p.kill()
            p.wait()
    assert p.returncode == 128 + sig, err
    assert err.strip().splitlines() == ["error: interrupted; no result written"], err
    assert sorted(os.listdir(out)) == ["recording.rrd"]  # no result.h5, no .partial
    assert len(_recorded_steps(rec)) >= 25


def test_same_case_gives_bitwise_identical_results(tmp_path, taichi_f64):
    case = _setup(tmp_path)
    for name in ("a", "b"):
        assert main(["run", str(case), "--out", str(tmp_path / name), "--quiet"]) == 0
    with h5py.File(tmp_path / "a" / "result.h5") as fa, h5py.File(tmp_path / "b" / "result.h5") as fb:
        names = []
        fa.visit(lambda n: names.append(n) if isinstance(fa[n], h5py.Dataset) else None)
        assert len(names) >= 13
        for n in names:
            a, b = fa[n][()], fb[n][()]
            assert a.dtype == b.dtype and a.shape == b.shape, n
            assert a.tobytes() == b.tobytes(), n  # bitwise, NaN included
        assert fa.attrs["steps"] == fb.attrs["steps"] and fa.attrs["case"] == fb.attrs["case"]


def test_a_bad_override_is_blamed_on_set_not_on_the_case_file(tmp_path, capsys):
    case = _setup(tmp_path)
    assert main(["run", str(case), "--out", str(tmp_path / "out"), "--quiet", "--set", "solver.tolerance=-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --set solver.tolerance=-1: [solver] tolerance = -1: must be > 0 mm"], err


def test_a_case_file_with_a_byte_order_mark_reads_as_without(tmp_path):
    from fuzzy_mtled.app.case import load_case

    case = _setup(tmp_path)
    plain = load_case(str(case))
    case.write_bytes(b"\xef\xbb\xbf" + case.read_bytes())
    assert load_case(str(case)) == plain


def test_a_fuzziness_near_one_gives_the_hard_labels():
    """u_jk = 1 / sum_l (d_jk / d_jl)^(2 / (m - 1)) overflows in floating point for m near 1 (it raised a
    LinAlgError downstream); in logarithms it tends to the nearest-centroid labels."""
    from fuzzy_mtled.preprocessing.fcm import fuzzy_c_means

    x = np.concatenate([np.full(50, 0.1), np.full(50, 0.5), np.full(50, 0.9)]) + 0.01 * np.random.default_rng(0).standard_normal(150)
    res = fuzzy_c_means(x, np.array([[0.2], [0.45], [0.8]]), m=1.001)
    assert np.isfinite(res.memberships).all()
    np.testing.assert_allclose(res.memberships.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.memberships.argmax(axis=1), np.repeat([0, 1, 2], 50))
    assert res.memberships.max(axis=1).min() > 0.999
    np.testing.assert_allclose(res.centroids.ravel(), [0.1, 0.5, 0.9], atol=0.01)


def test_the_non_convergence_message_names_the_test_that_held_the_run():
    from fuzzy_mtled.taichi_kernels.relax import _why_not

    assert "windowed estimate 0.02 mm > tolerance 0.01 mm" in _why_not(0.008, 0.02, 50, 50, 0.01)
    assert "below the tolerance 0.01 mm for only the last 12 of the consecutive = 50 steps" in _why_not(0.00838, float("nan"), 12, 50, 0.01)
    assert "too short for the windowed check" in _why_not(0.008, float("inf"), 60, 50, 0.01)
    assert "estimated error 0.03 mm > tolerance 0.01 mm" in _why_not(0.03, float("nan"), 0, 50, 0.01)


def _endless(tmp):
    """A case that cannot end by itself (see the kill test below)."""
    return _setup(tmp, [("max_steps = 4000", "max_steps = 1000000\nconsecutive = 1000000")])


def _wait_for_solve(p, rec):
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None:
        if rec.exists() and len(_recorded_steps_so_far(rec)) >= 25:
            return
        time.sleep(0.2)
    raise AssertionError("the run ended before it was seen solving")


@pytest.mark.slow
def test_an_output_folder_in_use_is_refused_at_once_and_freed_when_its_run_is_killed(tmp_path):
    case = _endless(tmp_path)
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "run", str(case), "--out", str(out), "--quiet"],
                         stderr=subprocess.PIPE, text=True, env=mtled_env())
    try:
        _wait_for_solve(p, out / "recording.rrd")
        t = time.time()
        second = mtled("run", str(tmp_path / "case.toml"), "--out", str(out), "--quiet")
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: --out {out}: in use by another mtled run (pid {p.pid})"), lines
        assert time.time() - t < 30  # refused before any work (the first run still solving)
        assert p.poll() is None
        p.kill()  # SIGKILL: no clean-up runs, the lock file stays, the kernel drops the lock
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    (tmp_path / "short").mkdir()
    short = _setup(tmp_path / "short")
    third = mtled("run", str(short), "--out", str(out), "--quiet", "--set", "solver.tolerance=0.05")
    assert third.returncode == 0, third.stderr
    assert sorted(os.listdir(out)) == ["model.vtu", "recording.rrd", "result.h5"]  # the stale lock file is gone too


def test_an_interrupt_during_startup_is_one_line(tmp_path):
    case = _setup(tmp_path)
    p = subprocess.Popen([sys.executable, "-m", "fuzzy_mtled.app", "run", str(case), "--out", str(tmp_path / "out")], stderr=subprocess.PIPE,
                         text=True, env=mtled_env(), preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(0.6)  # importing NumPy, SciPy and the app
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    # 130, or the signal's own status (seen once under load, with the same single line): Python may end a process
    # by the signal it was interrupted with
    assert p.returncode in (128 + signal.SIGINT, -signal.SIGINT), err
    assert err.strip().splitlines() == ["error: interrupted; no result written"], err
    assert not (tmp_path / "out" / "result.h5").exists()


def test_results_appear_together_or_not_at_all(tmp_path, monkeypatch):
    """OutputFolder.publish: a writer interrupted (or failing) leaves no file of the set; an interrupt while the
    files are renamed into place waits until the last is in place."""
    from fuzzy_mtled.app import outputs

    # Python's own Ctrl-C handler, whatever this process inherited (a background job starts with SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _publish_checks(tmp_path, monkeypatch, outputs)
    finally:
        signal.signal(signal.SIGINT, previous)


def _publish_checks(tmp_path, monkeypatch, outputs):
    folder = outputs.OutputFolder(str(tmp_path / "out"), ("a.h5", "b.nii.gz"))
    with folder.claim():
        def interrupted(path):
            raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            folder.publish({"a.h5": lambda p: open(p, "w").write("a"), "b.nii.gz": interrupted})
        assert sorted(os.listdir(folder.path)) == [outputs.LOCK]
        replace = os.replace
        seen = []

        def replace_then_signal(src, dst):  # SIGINT arrives while the first file goes into place
            replace(src, dst)
            seen.append(sorted(f for f in os.listdir(folder.path) if not f.startswith(".")))
            if len(seen) == 1:
                os.kill(os.getpid(), signal.SIGINT)

        monkeypatch.setattr(outputs.os, "replace", replace_then_signal)
        with pytest.raises(KeyboardInterrupt):
            folder.publish({"a.h5": lambda p: open(p, "w").write("a"), "b.nii.gz": lambda p: open(p, "w").write("b")})
        assert seen == [["a.h5"], ["a.h5", "b.nii.gz"]]  # the interrupt was held until both were in place
    assert sorted(os.listdir(folder.path)) == ["a.h5", "b.nii.gz"]


@pytest.fixture
def small_disk(tmp_path):
    """A function size -> a fresh tmpfs of that size mounted in tmp_path (root and mount needed, else skipped)."""
    mounted = []

    def mount(size, readonly=False):
        d = tmp_path / f"disk{len(mounted)}"
        d.mkdir()
        opts = f"size={size}" + (",ro" if readonly else "")
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(d)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'mount failed'})")
        mounted.append(d)
        return d

    yield mount
    for d in mounted:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.mark.parametrize("size, fails", [("8k", "first outputs"), ("150k", "recording.rrd"), ("300k", "result.h5")])
@pytest.mark.slow
def test_a_full_disk_ends_the_run_with_one_line_and_no_partial_result(tmp_path, small_disk, size, fails):
    """Too little room for the recording's first frames (refused before the solve), for the recording mid-run, or
    for the results file: exit 1, one error line naming the lack of space, no result, no partial file, and a
    recording that reads back whole where one was started."""
    case = _setup(tmp_path)
    out = small_disk(size) / "out"
    p = mtled("run", str(case), "--out", str(out), "--quiet")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1, p.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and "no space left on device" in lines[0] and fails in lines[0], lines
    left = sorted(os.listdir(out)) if out.exists() else []
    assert left in ([], ["recording.rrd"]), left
    if left:
        assert len(_recorded_steps(out / "recording.rrd")) > 0


def test_a_read_only_output_location_is_refused_before_any_work(tmp_path, small_disk):
    case = _setup(tmp_path)
    disk = small_disk("64k", readonly=True)
    for out in (disk, disk / "new" / "deeper"):
        assert main(["run", str(case), "--out", str(out), "--quiet"]) == 2
    p = mtled("run", str(case), "--out", str(disk / "new"), "--quiet")
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "cannot write in" in lines[0] and "read-only file system" in lines[0], lines
    assert os.listdir(disk) == []


@pytest.mark.parametrize("writing", ["displacement.nii.gz", "result.h5"])
@pytest.mark.slow
def test_a_3d_run_terminated_while_writing_its_results_leaves_none(tmp_path, capsys, monkeypatch, taichi_f64, writing):
    """SIGTERM arrives while the NIfTI files or result.h5 are being written: no result file of the run is left,
    none half-written, and the previous run's results are gone (a folder never mixes two runs)."""
    import nibabel as nib

    from fuzzy_mtled.app import results
    from tests.phantoms import CASE3D

    n = (24, 22, 20)
    x, y, z = np.meshgrid(*[(np.arange(k) - (k - 1) / 2) / k for k in n], indexing="ij")
    inside = (x / 0.45) ** 2 + (y / 0.42) ** 2 + (z / 0.4) ** 2 <= 1
    img = np.where(inside, np.where((x / 0.1) ** 2 + (y / 0.2) ** 2 + (z / 0.15) ** 2 <= 1, 0.1, 0.5), 0.0)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    nib.save(nib.Nifti1Image(img.astype(np.float32), affine), str(tmp_path / "vol.nii.gz"))
    top = affine[:3, :3] @ np.array([(n[0] - 1) / 2 + 0.45 * n[0], (n[1] - 1) / 2, (n[2] - 1) / 2]) + affine[:3, 3]
    (tmp_path / "case.toml").write_text(CASE3D.format(cx=top[0], cy=top[1], cz=top[2]))
    out = tmp_path / "out"
    out.mkdir()
    for name in ("displacement.nii.gz", "warped.nii.gz", "result.h5"):
        (out / name).write_text("a previous run's output")
    inputs = _files(tmp_path)
    real = {"displacement.nii.gz": results.write_nifti, "result.h5": results.write_results}[writing]

    def write_then_terminate(path, *args):
        real(path, *args)  # the file is written (under its temporary name), then SIGTERM arrives
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)  # the handler raises here

    monkeypatch.setattr(results, "write_nifti" if writing.endswith(".nii.gz") else "write_results", write_then_terminate)
    code = main(["run", str(tmp_path / "case.toml"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 128 + signal.SIGTERM, err
    assert err == ["error: interrupted; no result written"], err
    assert sorted(os.listdir(out)) == ["recording.rrd"]
    assert len(_recorded_steps(out / "recording.rrd")) > 0
    after = _files(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("out/")} == {k: v for k, v in inputs.items() if not k.startswith("out/")}


def test_the_distribution_lists_every_package_under_one_import_name():
    """`pip install .` (not editable) installs what pyproject.toml lists: every folder of the three stages that
    is a package must be there (a missing app.verification made `mtled verify` fail once installed), each under
    the one import package fuzzy_mtled and mapped to its own folder, so no generic top-level name is installed;
    fuzzy_mtled's own __init__ (open_case) is app/_top's."""
    import pathlib
    import tomllib

    root = pathlib.Path(__file__).resolve().parents[1]
    tool = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {".".join(("fuzzy_mtled",) + p.parent.relative_to(root).parts)
             for top in ("app", "preprocessing", "taichi_kernels") for p in (root / top).rglob("__init__.py")}
    assert set(tool["packages"]) == found - {"fuzzy_mtled.app._top"} | {"fuzzy_mtled"}
    assert tool["package-dir"] == {"fuzzy_mtled": "app/_top"} | {f"fuzzy_mtled.{top}": top for top in ("app", "preprocessing", "taichi_kernels")}
    assert all(name == "fuzzy_mtled" or name.startswith("fuzzy_mtled.") for name in tool["packages"])


_PARALLEL_RUN = """
import hashlib, sys
import numpy as np
from fuzzy_mtled.app.case import load_case
from fuzzy_mtled.app.pipeline import prepare
from fuzzy_mtled.app.runtime import init_taichi
from fuzzy_mtled.taichi_kernels.relax import SolveSettings, solve
from fuzzy_mtled.taichi_kernels.solver import TLEDSolver
from fuzzy_mtled.taichi_kernels.system import build_system

init_taichi("cpu", "f64", threads=int(sys.argv[2]))
model = prepare(load_case(sys.argv[1])[0]).model
system = build_system(model)
solver = TLEDSolver(system, 4000, serial_pairs=0)  # every loop parallel, whatever the model's size
assert not solver.serial_volume and not solver.serial_contact and solver.chunks > 1
run = solve(model, SolveSettings(tolerance=0.02, max_steps=4000), system=system, solver_for=lambda *_: solver)
print(run.steps, hashlib.sha256(np.ascontiguousarray(run.nodal).tobytes()).hexdigest())
"""


@pytest.mark.slow
def test_parallel_runs_are_bitwise_the_same_on_one_and_two_threads(tmp_path):
    """The determinism claim where it can fail: every loop parallel (force chunks, the contact's two-block
    sweep), on one thread and on two, in fresh processes: the same steps and bitwise the same nodal state."""
    case = _setup(tmp_path)
    out = []
    for threads in (1, 2):
        p = subprocess.run([sys.executable, "-c", _PARALLEL_RUN, str(case), str(threads)], capture_output=True,
                           text=True, env=mtled_env(), timeout=300, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        assert p.returncode == 0, p.stderr
        out.append(p.stdout.strip().splitlines()[-1])
    assert out[0] == out[1], out

"""Reliability (issue 7): every bad input is one `error:` line with exit 2 and no result; failed and
interrupted solves keep their diagnostics and write no result; same case, bitwise-same results."""
import gzip
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from app.cli import main
from tests.phantoms import brain_phantom
from tests.test_cli import CASE, mtled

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


PATH = ('path = "img.npy"',)
SURFACE = ('type = "craniotomy"\ncentre = [64.0, 28.0]\nradius = 15.0\ndepth = 3.0', 'type = "surface-displacements"\npath = "u.csv"')
BAD_INPUTS = {
    # image files
    "image missing": ([(*PATH, 'path = "nothing.npy"')], {}, "nothing.npy: no such file"),
    "image unreadable": ([(*PATH, 'path = "junk.nii.gz"')], {"junk.nii.gz": b"not an image at all"}, "cannot read NIfTI"),
    "image truncated": ([(*PATH, 'path = "cut.nii.gz"')], {"cut.nii.gz": _truncated_nifti}, "cannot read NIfTI"),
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
    "init vs classes": ([("init = [0.5, 0.1, 0.9]", "init = [0.5, 0.1]")], {}, "init"),
    "init vs channels": ([("init = [0.5, 0.1, 0.9]", "init = [[0.5, 0.1], [0.1, 0.2], [0.9, 0.3]]")], {}, "init"),
    # loading
    "loading type": ([('type = "craniotomy"', 'type = "magic"')], {}, "type = 'magic'"),
    "craniotomy off the surface": ([("centre = [64.0, 28.0]", "centre = [500.0, 500.0]")], {}, "from the brain surface"),
    "csv header": ([SURFACE], {"u.csv": "x,y,dx,dy\n64,28,-2,0\n"}, "header"),
    "csv value": ([SURFACE], {"u.csv": "x,y,ux,uy\n64,28,-2,zero\n"}, "line 2: not a number"),
    "csv matches no node": ([SURFACE], {"u.csv": "x,y,ux,uy\n300,300,-2,0\n"}, "within match_distance"),
    # solver settings
    "unknown arch": ([("[solver]", '[solver]\narch = "tpu"')], {}, "arch = 'tpu'"),
    "tolerance <= 0": ([("max_steps = 4000", "max_steps = 4000\ntolerance = 0.0")], {}, "tolerance = 0.0: must be > 0"),
}


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_bad_input_table(tmp_path, capsys, name):
    edits, files, message = BAD_INPUTS[name]
    case = _setup(tmp_path, edits, files)
    out = tmp_path / "out"
    code = main(["run", str(case), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err
    assert "Traceback" not in err
    assert not out.exists() or not any(out.iterdir()), list(out.iterdir())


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
def test_a_run_killed_mid_solve_leaves_no_result_and_a_readable_recording(tmp_path, sig):
    # a run that cannot end by itself: converging needs a million consecutive steps below the tolerance, which
    # the step limit leaves no room for (a tight tolerance did not do: the small case relaxes to max |du| = 0
    # in 1650 steps, 0.75 s, and ended before the poll saw it)
    case = _setup(tmp_path, [("max_steps = 4000", "max_steps = 1000000\nconsecutive = 1000000")])
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.h5").write_text("a previous run's result")  # must not survive into the new run
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", ENABLE_TAICHI_HEADER_PRINT="0")
    # as a run in the foreground: a shell starts background jobs with SIGINT ignored, and Python then keeps
    # ignoring it (no KeyboardInterrupt), so a test run from such a job would wait on a solver Ctrl-C cannot stop
    p = subprocess.Popen([sys.executable, "-m", "app", "run", str(case), "--out", str(out), "--quiet"],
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

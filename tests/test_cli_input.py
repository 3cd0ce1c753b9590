"""What a new user hits: bad paths and files across the whole CLI, output directories that
cannot be written, run-name clashes, options that must not be silently ignored, signals.

Every bad input is one line on stderr naming the file (or option) and exits with status
2 before any work; a write failure is one line and a non-zero exit; nothing half-written
is left behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import child_env, read_line, swarm_cmd

from swarm.cli import main
from swarm.output.rundir import staging

# a run that would take minutes: refusing it fast proves no work was done first
LONG = ["--set", "duration_s=20000.0"]


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------ --out
def _out_cases(tmp: Path) -> dict[str, tuple[Path, str]]:
    (tmp / "afile").write_text("x")
    full = tmp / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    return {
        "parent-is-a-file": (tmp / "afile" / "run", "afile is not a directory"),
        "deeper-parent-is-a-file": (tmp / "afile" / "a" / "b", "afile is not a directory"),
        "out-is-a-file": (tmp / "afile", "exists and is not a directory"),
        "non-empty-dir": (full, "not empty"),
        "proc": (Path("/proc/swarm-cannot-be-here"), "cannot write in /proc"),
    }


@pytest.mark.parametrize("case", ["parent-is-a-file", "deeper-parent-is-a-file", "out-is-a-file",
                                  "non-empty-dir", "proc"])
def test_unwritable_out_refused_before_the_run(case: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out, why = _out_cases(tmp_path)[case]
    if case == "proc" and not Path("/proc/self").exists():
        pytest.skip("no /proc")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code, _, err = run_cli(["run", "v-straight", "--out", str(out), *LONG], capsys)
    line = one_line(err)
    assert code == 2 and str(out) in line and "--out" in line and why in line, line
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing created
    if case == "non-empty-dir":
        assert (out / "keep.txt").read_text() == "mine"


def test_empty_out_dir_is_a_fine_place(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "made-by-hand"
    out.mkdir()
    code, stdout, _ = run_cli(["run", "straight-clear", "--out", str(out), "--set", "duration_s=1.0",
                               "--no-figures", "--no-record"], capsys)
    assert code == 0 and (out / "metrics.json").exists() and str(out) in stdout
    assert not list(tmp_path.glob(".*partial*"))


def test_clash_at_the_final_rename_keeps_the_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with staging(out) as st:
        (st.tmp / "metrics.json").write_text("{}")
        out.mkdir()  # someone else took the name meanwhile
        (out / "theirs.txt").write_text("theirs")
    assert st.out == tmp_path / "run-2" and (st.out / "metrics.json").read_text() == "{}"
    assert (out / "theirs.txt").read_text() == "theirs"
    assert not list(tmp_path.glob(".*partial*"))


def test_concurrent_default_named_runs_each_get_their_own_directory(tmp_path: Path) -> None:
    seeds = [1, 2, 3, 3]  # two with the same seed, started in the same second
    procs = [subprocess.Popen(swarm_cmd("run", "straight-clear", "--seed", str(k), "--set",
                                        "duration_s=2.0", "--no-figures", "--no-record", "--quiet"),
                              cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in seeds]
    outs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        outs.append(tmp_path / stdout.strip())
    assert len(set(outs)) == len(seeds)
    for out, seed in zip(outs, seeds, strict=True):
        assert out.parent == tmp_path / "runs" and f"-s{seed}-" in out.name
        assert json.loads((out / "metrics.json").read_text())["seed"] == seed
    assert not list((tmp_path / "runs").glob(".*partial*"))


# ------------------------------------------------------------------ files that are not TOML
def test_non_utf8_scenario_and_formation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scen = tmp_path / "scen.toml"
    scen.write_bytes(b'name = "x"\nformation = "v"\n\xff\xfe\x00 garbage\n')
    code, _, err = run_cli(["run", str(scen), "--out", str(tmp_path / "o")], capsys)
    line = one_line(err)
    assert code == 2 and "scen.toml" in line and "UTF-8" in line and "line 3" in line
    form = tmp_path / "form.toml"
    form.write_bytes(b'name = "f"\n[[uav]]\nid = 1\nslot = [0.0, 0.0] \x80\n')
    scen.write_text('name = "x"\nformation = "form.toml"\n')
    code, _, err = run_cli(["run", str(scen), "--out", str(tmp_path / "o")], capsys)
    line = one_line(err)
    assert code == 2 and "form.toml" in line and "line 4" in line
    assert not (tmp_path / "o").exists()


def test_set_error_blames_the_override(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run_cli(["run", "v-straight", "--set", "control.kp=-1", "--out", str(tmp_path / "o")],
                           capsys)
    line = one_line(err)
    assert code == 2 and "--set control.kp" in line and "built-in" not in line
    code, _, err = run_cli(["run", "v-straight", "--seed", "-4", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "--seed" in one_line(err)
    # an override that is valid alone but breaks a rule of the file's other keys: both named
    code, _, err = run_cli(["run", "v-straight", "--set", "control.vx_max_mps=1.0"], capsys)
    line = one_line(err)
    assert code == 2 and "leader.speed_mps" in line and "--set control.vx_max_mps" in line


# ------------------------------------------------------------------ every subcommand, real processes
def _paths(tmp: Path) -> dict[str, Path]:
    bad = tmp / "binary.toml"
    bad.write_bytes(b"name = 1\n\xc3\x28\xa0\xa1 binary\n")
    badjson = tmp / "binary.json"
    badjson.write_bytes(b'{"scenario": "\xff"}')
    (tmp / "adir").mkdir()
    (tmp / "afile").write_text("x")
    fifo = tmp / "fifo.toml"
    os.mkfifo(fifo)
    return {"binary": bad, "binary-json": badjson, "dir": tmp / "adir", "fifo": fifo,
            "notdir": tmp / "afile" / "x.toml", "under-file": tmp / "afile" / "out"}


CONNECT = ["--connect", "tcp/127.0.0.1:9"]  # never reached: the input is refused first
SWEEP = [
    ("run-binary", ["run", "{binary}"], "{binary}"),
    ("run-dir", ["run", "{dir}"], "{dir}"),
    ("run-fifo", ["run", "{fifo}"], "{fifo}"),
    ("run-notdir", ["run", "{notdir}"], "{notdir}"),
    ("run-out", ["run", "straight-clear", "--out", "{under-file}"], "{under-file}"),
    ("check-binary", ["check", "{binary}"], "{binary}"),
    ("check-dir", ["check", "{dir}"], "{dir}"),
    ("check-fifo", ["check", "{fifo}"], "{fifo}"),
    ("experiment-binary", ["experiment", "{binary}"], "{binary}"),
    ("experiment-dir", ["experiment", "{dir}"], "{dir}"),
    ("experiment-out", ["experiment", "layers", "--out", "{under-file}"], "{under-file}"),
    ("world-binary", ["world", "{binary}", *CONNECT], "{binary}"),
    ("world-dir", ["world", "{dir}", *CONNECT], "{dir}"),
    ("world-json", ["world", "{binary-json}", *CONNECT], "{binary-json}"),
    ("world-out", ["world", "straight-clear", *CONNECT, "--out", "{under-file}"], "{under-file}"),
    ("monitor-save-dir", ["monitor", *CONNECT, "--save", "{dir}"], "{dir}"),
    ("monitor-save-under-file", ["monitor", *CONNECT, "--save", "{under-file}"], "{under-file}"),
    ("router-listen", ["router", "--insecure", "--listen", "tcp/127.0.0.1:70000"], "70000"),
    ("agent-connect", ["agent", "--id", "2", "--connect", "127.0.0.1:7447"], "127.0.0.1:7447"),
]


@pytest.mark.parametrize("case,args,where", SWEEP, ids=[c[0] for c in SWEEP])
def test_every_subcommand_bad_path_one_line_exit_2(case: str, args: list[str], where: str,
                                                    tmp_path: Path) -> None:
    paths = {k: str(v) for k, v in _paths(tmp_path).items()}
    argv = [a.format(**paths) for a in args]
    p = subprocess.run(swarm_cmd(*argv), env=child_env(), capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    assert p.returncode == 2, (p.returncode, p.stderr)
    line = one_line(p.stderr)
    assert where.format(**paths) in line, line


# ------------------------------------------------------------------ options that do something
def test_rerun_with_the_inprocess_engine_is_refused(capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    code, _, err = run_cli(["run", "v-straight", "--rerun=save", "--out", str(tmp_path / "o")], capsys)
    line = one_line(err)
    assert code == 2 and "--rerun" in line and "lockstep" in line and not (tmp_path / "o").exists()


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    from swarm import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"swarm {__version__}"


def test_no_maintenance_is_said(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, _ = run_cli(["run", "straight-clear", "--no-maintenance", "--seed", "4", "--set",
                            "duration_s=1.0", "--no-figures", "--no-record"], capsys)
    assert code == 0 and "maintenance off" in out.splitlines()[0]
    [run] = (tmp_path / "runs").iterdir()
    assert "-nomaint-s4-" in run.name
    assert json.loads((run / "metrics.json").read_text())["maintenance"] is False


def test_summary_flags_a_uav_below_d_safe(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r"
    code, stdout, _ = run_cli(["run", "v-straight", "--out", str(out), "--no-figures", "--no-record"],
                              capsys)
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["uav"]["5"]["below_d_safe_s"] > 1.0 and m["uav"]["5"]["min_clearance_m"] < 2.0
    assert m["uav"]["3"]["below_d_safe_s"] == 0.0  # held at d_safe
    row5 = next(ln for ln in stdout.splitlines() if ln.split()[:1] == ["5"])
    row3 = next(ln for ln in stdout.splitlines() if ln.split()[:1] == ["3"])
    assert "<" in row5 and "<" not in row3
    assert any(ln.startswith("< closer to an obstacle than d_safe") and "UAV 5" in ln
               for ln in stdout.splitlines())


def test_check_explains_in_plain_words(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["check", "v:1"], capsys)
    assert code == 0
    lines = out.splitlines()
    assert "3 UAVs, 1 layer" in lines[0] and "1 layers" not in out
    assert sum(ln.lstrip().startswith("->") for ln in lines) == 3
    assert "can be flown" in out


# ------------------------------------------------------------------ signals and full disks
def test_sigterm_of_an_inprocess_run_exits_143_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "r"
    p = subprocess.Popen(swarm_cmd("run", "v-straight", "--out", str(out), *LONG), env=child_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        line = read_line(p, 60.0, stderr=True)
        assert str(out) in line, line  # the run has started
        p.send_signal(signal.SIGTERM)
        p.wait(60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = p.stderr.read().decode()  # type: ignore[union-attr]
    assert p.returncode == 143, err
    assert "Traceback" not in err and "nothing written" in err
    assert not out.exists() and not list(tmp_path.glob(".*partial*"))


def test_a_swallowed_sigterm_still_stops_an_inprocess_run() -> None:
    """A SIGTERM whose raise lands where Python swallows exceptions (a __del__, a GC
    callback) is remembered: the in-process engine's loop raises it again."""
    from swarm.core.config import load_scenario
    from swarm.core.errors import Interrupted, check_interrupted, clear_interrupted, raise_interrupted
    from swarm.engines.inproc import run_inprocess

    try:
        try:
            raise_interrupted(int(signal.SIGTERM))
        except Interrupted:
            pass  # swallowed, as in a __del__
        with pytest.raises(Interrupted) as e:
            run_inprocess(load_scenario("v-straight", ["duration_s=20000.0"]))
        assert e.value.signum == int(signal.SIGTERM)
    finally:
        clear_interrupted()
    check_interrupted()  # cleared: no raise


@pytest.fixture
def tiny_fs(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A 2 MB tmpfs (needs root and mount(2)): a disk that fills up during a run."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_full_disk_is_one_line_and_no_partial_directory(tiny_fs: Path) -> None:
    out = tiny_fs / "run"
    p = subprocess.run(swarm_cmd("run", "v-straight", "--out", str(out)), env=child_env(),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    err = p.stderr.strip().splitlines()[-1]
    assert str(out) in err and "No space left on device" in err and "cannot write" in err, p.stderr
    assert list(tiny_fs.iterdir()) == []


def test_cli_module_entry_point_version() -> None:
    p = subprocess.run([sys.executable, "-m", "swarm", "--version"], env=child_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("swarm ")


@pytest.mark.timeout(120)
def test_full_disk_in_a_lockstep_run_is_one_line(tiny_fs: Path, no_orphans: None) -> None:
    """The world cannot write the run directory: one line from the launcher, exit 1,
    nothing left on the disk, no process left running."""
    out = tiny_fs / "run"
    p = subprocess.run(swarm_cmd("run", "v-straight", "--engine", "lockstep", "--out", str(out)),
                       env=child_env(), capture_output=True, text=True, timeout=110)
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    err = p.stderr.strip().splitlines()[-1]
    assert err.startswith(f"swarm: error: {out}: cannot write") and "No space left on device" in err, p.stderr
    assert list(tiny_fs.iterdir()) == []

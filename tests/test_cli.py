"""The command line: a user's mistake is one line `casf: error: ...` and exit status 2, never a traceback."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import casf
from casf.cli import main


@pytest.mark.parametrize("argv, message", [
    (["bench", "barrier", "--scenes", "nope"], "unknown barrier scene 'nope'"),
    (["bench", "sdf", "--scenes", "nope"], "unknown SDF scene 'nope'; choose from sphere, vase, box, torus, link, u-shape"),
    (["bench", "sdf", "--scenes", "sphere,nope", "--steps", "1000000"], "unknown SDF scene 'nope'"),  # before the sphere's fit
    (["bench", "lasa", "--shapes", "Nope", "--quick", "--no-progress"], "unknown LASA shape 'Nope'; choose from"),
    (["bench", "lasa", "--scenario", "/no/such/file.json", "--quick"], "cannot read scenario /no/such/file.json: [Errno 2]"),
    (["bench", "lasa", "--methods", "magic", "--quick"], "unknown method 'magic'"),
    (["bench", "lasa", "--start-copies", "-1", "--quick"], "need start_copies >= 0"),
    (["bench", "lasa", "--observation", "position-velocity-start", "--quick"], "position-velocity-start) needs start_copies >= 1"),
    (["bench", "lasa", "--detour-copies", "2", "--detour-decay", "0", "--quick"], "detour_decay > 0"),
    (["bench", "lasa", "--commanded-velocity", "1.5", "--quick"], "commanded_velocity must be in [0, 1], got 1.5"),
    (["bench", "lasa", "--restore-speed", "0.5", "--quick"], "restore_speed must be a finite factor >= 1 (1: off), got 0.5"),
    (["bench", "lasa", "--side", "left", "--quick"], "argument --side: invalid choice: 'left'"),
    (["bench", "lasa", "--action-horizon", "16", "--quick"], "action_horizon must be in [1, pred_horizon - 1 = 15], got 16"),
    (["bench", "pusht", "--policy", "p", "--protocol", "sfp", "--episodes", "0"], "episodes must be a positive integer"),
    (["bench", "pusht", "--policy", "p", "--first-seed", "-5"], "first_seed must be a non-negative integer"),
    (["bench", "arm", "--policy", "p", "--episodes", "60", "--max-seeds", "50"], "need 1 <= --episodes <= --max-seeds"),
    (["bench", "arm", "--policy", "p", "--budget-ms", "-1"], "--budget-ms must be >= 0"),
    (["run", "--policy", "p", "--sim", "--budget-ms", "nan"], "--budget-ms must be >= 0"),
    (["bench", "barrier", "--steps", "0"], "--steps must be a positive number, got 0"),
    (["bench", "barrier", "--speeds", ""], "--speeds must be comma-separated positive numbers"),
    (["bench", "arm-barrier", "--rollouts", "0"], "--rollouts must be a positive number, got 0"),
    (["bench", "speed", "--device", "tpu"], "--device 'tpu' is not a torch device"),
    (["bench", "speed", "--dims", "-2"], "--dims must be comma-separated positive integers, got '-2'"),
    (["bench", "speed", "--threads", "-1"], "--threads and --obstacles must be >= 0"),
    (["bench", "sdf", "--samples", "0"], "--samples must be a positive number, got 0"),
    (["bench", "sdf", "--lambda-eik", "nan"], "non-negative loss weights"),
    (["plot", "shaping", "--resolution", "1"], "--resolution must be >= 2"),
    (["bench", "lasa", "--gain", "nan", "--quick"], "SFPConfig.gain must be a finite number >= 0, got nan"),
    (["bench", "lasa", "--sigma0", "inf", "--quick"], "SFPConfig.sigma0 must be a finite number > 0, got inf"),
    (["bench", "lasa", "--detour-sigma", "inf", "--quick"], "finite detour_sigma > 0"),
    (["bench", "lasa-sweep", "--quick", "--folds", "1,1"], "validation folds must differ, got [1, 1]"),
    (["bench", "speed", "--arm-only", "--robots", ""], "--arm-only measures the arm step only"),
    (["bench", "speed", "--robots", "bogus"], "unknown robot 'bogus'"),
    (["fit-sdf", "scene:sphere", "--out", "f.safetensors", "--samples", "4"], "--samples must be at least 100"),
    (["fit-sdf", "scene:sphere", "--out", "f.safetensors", "--lambda-eik", "inf"], "finite non-negative loss weights"),
    (["bench", "barrier", "--json", f"{sys.executable}/r.json"], f"--json '{sys.executable}/r.json' lies under"),
    (["bench", "pusht", "--policy", "p", "--margin", "nan"], "--margin must be a finite number >= 0, got nan"),
    (["fit-sdf", "scene:sphere", "--out", "f.safetensors", "--plot", "slices.badext"], "--plot 'slices.badext': give a picture file"),
    (["bench", "lasa", "--shapes", ",", "--quick"], "no LASA shape named in ','"),
    (["bench", "lasa", "--methods", ",", "--quick"], "no method named in ','"),
    (["bench", "lasa-sweep", "--methods", "none", "--quick"],
     "lasa-sweep has grids for cbf, casf, casf-barrier, casf-directional; got none"),
    (["bench", "lasa-sweep", "--folds", "5,x", "--quick"], "--folds must be comma-separated >= 0 integers, got '5,x'"),
    (["bench", "lasa-sweep", "--folds", "6", "--quick"],
     "a validation fold must be one of the training demonstrations (0, 1, 2, 3, 4, 5), got 6"),
    (["bench", "lasa", "--json", ".", "--quick"], "--json '.' is a directory; give a file"),
    (["bench", "lasa", "--cache", sys.executable, "--quick"], "is a file; give a folder"),
    # an OSError from the user's path: one line too
    (["demo", "--quick", "--out", sys.executable], f"--out '{sys.executable}' is a file; give a folder"),
    (["bench", "lasa", "--train-steps", "0", "--quick"], "--train-steps must be a positive number, got 0"),
    (["bench", "barrier", "--seed", "-1"], "--seed must be a non-negative integer below 2**63, got -1"),
    (["bench", "lasa", "--observation", "nope"], "argument --observation: invalid choice: 'nope'"),  # argparse's own: one line
    (["nosuch"], "invalid choice: 'nosuch'"),
    (["bench", "lasa", "--gain"], "expected one argument (see 'casf bench lasa --help')"),
])
def test_user_mistakes_are_one_line_errors(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("casf: error: ") and message in err[0], err  # one line: no traceback


def test_bench_barrier_writes_a_table_and_json(tmp_path, capsys):
    import json

    main(["bench", "barrier", "--scenes", "wedge", "--rollouts", "20", "--steps", "20", "--speeds", "10",
          "--no-progress", "--json", str(tmp_path / "b.json")])
    out = capsys.readouterr().out
    assert "| wedge | barrier | 10 |" in out
    report = json.loads((tmp_path / "b.json").read_text())
    assert report["command"].startswith("casf bench barrier --scenes wedge")
    assert {r["mode"] for r in report["rows"]} == {"barrier", "directional"} and all(r["min_clearance"] >= -1e-12 for r in report["rows"])


def test_demo_runs_end_to_end(tmp_path):
    main(["demo", "--quick", "--out", str(tmp_path / "demo"), "--cache", str(tmp_path / "cache"), "--no-progress"])
    written = {p.name for p in (tmp_path / "demo").iterdir()}
    assert {"shaping.png", "lasa_Sshape.png", "lasa_sshape.json", "lasa_sshape_trajectories.npz"} <= written
    rows = {r["method"]: r for r in json.loads((tmp_path / "demo" / "lasa_sshape.json").read_text())["rows"]}
    assert rows["none"]["mpd"] > 0.0 and rows["casf-barrier"]["mpd"] == 0.0 and rows["casf-directional"]["mpd"] == 0.0


def test_report_source_digest_names_the_code_outside_a_checkout(tmp_path):
    """A copy of src (no git) still says which code wrote a JSON: the same digest as the checkout, another after an edit."""
    import shutil

    from casf.bench.report import source

    copy = tmp_path / "src"
    shutil.copytree(Path(casf.__file__).resolve().parent, copy / "casf", ignore=shutil.ignore_patterns("__pycache__"))
    probe = [sys.executable, "-c", "import json; from casf.bench.report import source; print(json.dumps(source()))"]

    def digest_of_copy() -> dict:
        done = subprocess.run(probe, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(copy)}, check=True)
        return json.loads(done.stdout)

    copied = digest_of_copy()
    assert copied["commit"] is None and copied["sha256"] == source()["sha256"]
    with open(copy / "casf" / "handler.py", "a") as f:
        f.write("\n# an edit\n")
    assert digest_of_copy()["sha256"] != copied["sha256"]


def test_bad_input_files_are_clear_errors(tmp_path):
    """A LASA scenario in 3-D or with a miscased shape, a file no point-cloud or mesh reader takes: ValueErrors naming the file."""
    from casf.bench.lasa import load_scenario
    from casf.bench.sdf import fit_source
    from casf.fields.sdf_fit import SDFFitConfig

    spec = {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 0.2}
    (tmp_path / "3d.json").write_text(json.dumps({"Sshape": [spec]}))
    (tmp_path / "case.json").write_text(json.dumps({"sshape": [{**spec, "center": [0.0, 0.0]}]}))
    with pytest.raises(ValueError, match=r"Sshape\[0\] is 3-D; LASA obstacles are 2-D"):
        load_scenario(tmp_path / "3d.json")
    with pytest.raises(ValueError, match="unknown LASA shape 'sshape'"):
        load_scenario(tmp_path / "case.json")
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "mesh.json").write_text("{}")
    for name, message in (("empty.npz", "not a point cloud .npz"), ("mesh.json", "not a mesh trimesh can read")):
        with pytest.raises(ValueError, match=message):
            fit_source(str(tmp_path / name), SDFFitConfig(steps=1), 10, False)


@pytest.mark.parametrize("text, message", [
    ('{"obstacles": [], "features": 5}', '"features" must be a list of numbers, got 5'),
    ('{"obstacles": [], "features": ["a"]}', '"features" must be a list of numbers'),
    ("", "cannot read scene s.json"),
])
def test_a_bad_run_scene_is_one_line_before_the_policy_loads(text, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("s.json").write_text(text)
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--policy", "no-such-policy", "--sim", "--scene", "s.json"])  # the scene is read first
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and message in err[0], err


def test_library_entry_points_check_their_numbers(tmp_path):
    """The benchmarks, filters and generators called from Python name a bad count or level, as the CLI does."""
    import torch

    from casf import CASF, CBFQP, HardProjection, Robot, Sphere
    from casf.arm.demos import generate_demos
    from casf.bench.arm_barrier import run_arm_barrier
    from casf.bench.barrier import run_barrier
    from casf.bench.speed import run_arm_speed, run_speed
    from casf.envs.pusht import load_scenario
    from casf.fields.sdf_fit import samples_from_points

    for call, message in (
        (lambda: run_barrier(rollouts=0), "rollouts must be an integer >= 1, got 0"),
        (lambda: run_arm_barrier(steps=0), "steps must be an integer >= 1, got 0"),
        (lambda: run_arm_barrier(dt=float("nan")), "dt must be a finite number > 0, got nan"),
        (lambda: run_speed(batches=[]), "batches must name at least one size"),
        (lambda: run_speed(dims=[2, -2]), "dims must be an integer >= 1, got -2"),
        (lambda: run_arm_speed(batches=[1], obstacles=-1), "obstacles must be an integer >= 0, got -1"),
        (lambda: CASF(Sphere([0.0, 0.0], 0.2), margin=float("inf")), "margin must be a finite number >= 0, got inf"),
        (lambda: CBFQP(Sphere([0.0, 0.0], 0.2), margin=-1.0), "margin must be a finite number >= 0, got -1.0"),
        (lambda: HardProjection(Sphere([0.0, 0.0], 0.2), margin=float("nan")), "margin must be a finite number >= 0, got nan"),
        (lambda: generate_demos(Robot.load("ur5e"), "hammer", 1, posture_noise=float("inf")), "posture_noise must be a finite number >= 0"),
        (lambda: samples_from_points(torch.ones(5, 3), torch.ones(5, 3)), "the 5 points coincide"),
        (lambda: load_scenario({"obstacles": [{"type": "sphere", "center": [100, 100], "radius": "10"}]}),
         "radius must be a number, got '10'"),
    ):
        with pytest.raises(ValueError, match=re.escape(message)):
            call()


def test_a_lasa_start_inside_an_obstacle_is_refused_before_training(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("huge.json").write_text(json.dumps({"Sshape": [{"type": "sphere", "center": [0.0, 0.0], "radius": 100.0}]}))
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "lasa", "--shapes", "Sshape", "--scenario", "huge.json", "--quick", "--no-progress", "--cache", "c"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and "Sshape: start 0 (" in err[0] and "lies inside its obstacles" in err[0], err
    assert not Path("c").exists()  # refused before any policy was trained


def test_resume_without_a_train_state_says_it_starts_over(tmp_path, capsys):
    from argparse import Namespace

    from casf.cli.args import note_resume

    note_resume(Namespace(resume=True, out=str(tmp_path)))
    assert f"no train state in {tmp_path} to resume: training from step 0" in capsys.readouterr().err
    (tmp_path / "train_state.safetensors").write_bytes(b"")
    note_resume(Namespace(resume=True, out=str(tmp_path)))
    note_resume(Namespace(resume=False, out=str(tmp_path / "nowhere")))
    assert capsys.readouterr().err == ""


def test_lasa_sweep_on_a_validation_fold_prints_its_choice_and_writes_json(tmp_path, capsys):
    """`casf bench lasa-sweep --folds 5`: every candidate's score, the choice and where it was made, a JSON with both."""
    main(["bench", "lasa-sweep", "--shapes", "Line", "--methods", "cbf", "--quick", "--folds", "5", "--cache", str(tmp_path / "c"),
          "--json", str(tmp_path / "s.json"), "--no-progress"])
    out = capsys.readouterr().out
    assert "the rollouts from the held-out starts of validation folds 5" in out
    report = json.loads((tmp_path / "s.json").read_text())
    assert report["folds"] == [5] and report["shapes"] == ["Line"] and report["command"].startswith("casf bench lasa-sweep")
    assert [r["params"]["gamma"] for r in report["rows"]] == [1.0, 2.0, 5.0, 10.0, 20.0]
    best = min([r for r in report["rows"] if r["feasible"]] or report["rows"], key=lambda r: r["masked_frechet"])
    assert report["chosen"] == {"cbf": best["params"]} and f"cbf: {best['params']}" in out


def test_fit_sdf_writes_the_field_and_a_report_with_its_command(tmp_path, capsys):
    out, report = tmp_path / "sphere.safetensors", tmp_path / "m.json"
    main(["fit-sdf", "scene:sphere", "--out", str(out), "--steps", "20", "--samples", "400", "--json", str(report), "--no-progress"])
    data = json.loads(report.read_text())
    assert out.is_file() and data["command"].startswith("casf fit-sdf scene:sphere") and data["seed"] == 0
    assert data["task"] == "fit-sdf" and data["source"] == "scene:sphere" and "surface_max_error" in data["rows"][0]
    assert "torch" in data["environment"]


@pytest.fixture
def no_heavy_work(monkeypatch):
    """Loading a robot or the PushT data, generating, fitting, training, running a benchmark or drawing a figure
    fails the test: a command must refuse a bad file, format or name before any of them."""
    import casf.arm.demos
    import casf.bench.barrier
    import casf.bench.pusht
    import casf.bench.sdf
    import casf.data.pusht
    import casf.plots.robot_figure
    import casf.plots.shaping_figure
    from casf.robots import Robot

    def heavy(*args, **kwargs):
        pytest.fail("the command began its work before it checked its options")

    monkeypatch.setattr(Robot, "load", heavy)
    for module, name in ((casf.data.pusht, "load_pusht"), (casf.bench.pusht, "train_pusht"), (casf.arm.demos, "generate_demos"),
                         (casf.bench.sdf, "fit_source"), (casf.bench.barrier, "run_barrier"),
                         (casf.plots.shaping_figure, "plot_shaping"), (casf.plots.robot_figure, "plot_robot")):
        monkeypatch.setattr(module, name, heavy)


def _checkpoint(folder: Path, name: str, kind: str, weights: bytes, **meta) -> Path:
    """A checkpoint's two files: ``weights`` as the .safetensors, the JSON of ``kind`` with ``meta`` beside it."""
    (folder / f"{name}.safetensors").write_bytes(weights)
    (folder / f"{name}.json").write_text(json.dumps({"format": kind, "version": 1, **meta}))
    return folder / f"{name}.safetensors"


NO_TENSORS = (2).to_bytes(8, "little") + b"{}"  # a safetensors file holding nothing: a header and no data


@pytest.mark.parametrize("argv, message", [
    (["bench", "arm", "--policy", "nope"], "arm policy not found: nope (train one with `casf train arm`)"),
    (["bench", "arm", "--policy", "empty.safetensors"], "empty.safetensors is not a readable safetensors file (0 bytes"),
    (["bench", "arm", "--policy", "notes.txt"], "notes.txt is not a checkpoint: a checkpoint is a .safetensors file"),
    (["bench", "arm", "--policy", "arm/policy.safetensors", "--scenario", "none.json"],
     "scene file none.json holds no obstacles; for episodes without any give --scenario free"),
    (["run", "--sim", "--policy", "nope"], "arm policy not found: nope"),
    (["bench", "pusht", "--policy", "notes.txt", "--data", "."], "notes.txt is not a checkpoint"),
    (["bench", "pusht", "--policy", "nope", "--scenario", "nope"], "unknown PushT scenario 'nope'"),
    (["bench", "pusht", "--policy", "nope", "--methods", "magic"], "unknown method 'magic'"),
    (["plot", "shaping", "--out", "x.xyz"], "--out 'x.xyz': give a picture file (.avif"),
    (["plot", "robot", "--out", "x.xyz"], "--out 'x.xyz': give a picture file"),
    (["gen-demos", "--count", "0"], "--count must be a positive number, got 0"),
    (["gen-demos", "--out", "d.txt"], "--out 'd.txt': give a .safetensors file, e.g. 'd.safetensors'"),
    (["fit-sdf", "scene:sphere", "--out", "d.txt"], "--out 'd.txt': give a .safetensors file"),
    (["bench", "lasa", "--quick", "--trajectories", "t.txt"], "--trajectories 't.txt': give a .npz file, e.g. 't.npz'"),
    (["bench", "barrier", "--alpha", "0"], "--alpha must be a positive number, got 0.0"),
    (["train", "pusht", "--obs", "image", "--resume", "--out", "state-run"],
     "train_state.safetensors is the training of a state policy, not --obs image: give --obs state, or a fresh --out"),
])
def test_bad_files_formats_and_names_are_refused_before_any_work(argv, message, no_heavy_work, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("empty.safetensors").write_bytes(b"")
    Path("empty.json").write_text(json.dumps({"format": "casf-streaming-flow-policy", "version": 1,
                                              "notes": {"kind": "arm", "robot": "panda", "task": "pillar"}}))
    Path("notes.txt").write_text("a policy?")
    Path("none.json").write_text("[]")
    for folder in ("arm", "state-run"):
        Path(folder).mkdir()
    _checkpoint(Path("arm"), "policy", "casf-streaming-flow-policy", NO_TENSORS,
                notes={"kind": "arm", "robot": "panda", "task": "pillar"})
    _checkpoint(Path("state-run"), "train_state", "casf-train-state", NO_TENSORS, notes={"task": "pusht", "obs": "state"})
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()  # one line: no traceback, no progress bar drawn first
    assert exit_info.value.code == 2 and len(err) == 1 and err[0].startswith("casf: error: ") and message in err[0], err


def test_the_barrier_benchmark_refuses_no_barrier():
    from casf.bench.barrier import run_barrier

    with pytest.raises(ValueError, match=re.escape("alpha must be a finite number > 0, got 0.0")):
        run_barrier(alpha=0.0)


def test_no_obstacle_is_no_clearance_in_the_arm_table():
    """The episodes without an obstacle (the unobstructed reference, --scenario free) print n/a, not MuJoCo's stand-in 1 m."""
    from casf.bench.arm import format_table

    row = {"robot": "panda", "task": "pillar", "method": "none", "collision_rate": 0.0, "max_penetration": 0.0, "min_clearance": 1.0,
           "success_rate": 1.0, "path_length": 1.0, "deviation": 0.0, "joint_rms": 0.0, "joint_limit_violations": 0, "step_ms": 1.0}
    free, body = format_table([{**row, "scenario": "free", "with_obstacles": False},
                               {**row, "scenario": "body", "with_obstacles": True, "min_clearance": 0.012}]).splitlines()[2:]
    assert "| n/a | n/a |" in free and "1000.0" not in free
    assert "| 0.0 | 12.0 |" in body


def test_bench_speed_pins_one_torch_thread_and_says_so(tmp_path, capsys):
    import torch

    torch.set_num_threads(2)
    try:
        main(["bench", "speed", "--dims", "2", "--constraints", "1", "--batches", "1", "--min-time", "0.001", "--robots", "",
              "--json", str(tmp_path / "s.json")])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(1)
    assert "torch threads: 1\n" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["environment"]["torch_threads"] == 1

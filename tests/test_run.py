"""`edge-runtime run` end to end: exit codes, summary, logs, Ctrl-C."""

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from edge_runtime.app.cli import main
from edge_runtime.device_map import DEVICE_MAPS_DIR

pytestmark = pytest.mark.slow  # minutes of export, install or real-time runs


def test_run_two_episodes_no_realtime(tmp_path, capsys):
    code = main(["run", "--episodes", "2", "--no-realtime", "--port", "0", "--log-dir", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0
    assert "episodes 2" in out and "barrier  p50" in out and "energy: unavailable" in out
    assert "oracle boxes from the simulator" in out and "flow     p50" in out
    assert "startup: first step" in out and "loading the arm model" in out  # where the wait went
    logs = sorted(tmp_path.glob("*/episode_*.json"))  # runs/<run-id>/
    assert len(logs) == 2
    log = json.loads(logs[0].read_text())
    assert len(log["true"]) == len(log["estimated"]) == log["steps"] <= 160
    assert "condition" in out.split("episodes 2")[0]  # the per-episode lines come first


def test_real_rig_map_without_hardware_exits_2_naming_every_missing_part(tmp_path, capsys):
    shipped = Path("device_maps/so101-d455.yaml")
    text = shipped.read_text()
    (tmp_path / "exports/grounding-dino").mkdir(parents=True)  # a folder, empty: not an export
    for rel in ("exports/pi05-deployed", "exports/grounding-dino"):
        text = text.replace(rel, str(tmp_path / rel))
    (tmp_path / "device_maps").mkdir()
    rig_map = tmp_path / "device_maps" / "so101-d455.yaml"
    rig_map.write_text(text)
    for dmap in (shipped, rig_map):  # no exports at all; an empty export folder
        assert main(["run", "--device-map", str(dmap), "--no-server"]) == 2
        captured = capsys.readouterr()
        err = captured.err.strip().splitlines()
        assert "Traceback" not in captured.err
        header, parts = err[0], err[1:]  # a short list: one missing part per line
        assert header.endswith(f"the real rig cannot start; {len(parts)} part(s) missing:"), err
        assert all(p.startswith("  - ") and not p.endswith("...") for p in parts)  # none cut off
        line = "\n".join(parts)
        assert "arm:" in line and "/dev/ttyACM0" in line and "my_so101_follower.json" in line
        assert "camera:" in line and "serial 000000000000" in line
        assert "d455_extrinsics.yaml" in line and "/dev/video4" in line
        assert "detector:" in line and "detector.xml" in line
        assert "pi0.5 policy:" in line and "pi05-deployed" in line
        assert (
            "edge-runtime[robot]" not in line
        )  # an install hint is the README's `pip install -e '.[robot]'`


def test_a_simulated_run_refuses_a_folder_that_holds_no_export(tmp_path, capsys):
    """`model_dir: /` or a link to /etc is a directory, but no export: one line at load."""
    (tmp_path / "etc_link").symlink_to("/etc")
    sim = Path("device_maps/sim.yaml").read_text()
    for model_dir, said in (("/", "detector.xml in it"), (tmp_path / "etc_link", "a link to /etc")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(
            sim.replace(
                "options: {max_hazards: 2}",
                f"options: {{max_hazards: 2, model_dir: {model_dir}}}",
            )
        )
        assert main(["run", "--device-map", str(bad), "--no-server", "--episodes", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "workloads.detector.options.model_dir" in err[0] and said in err[0], err


def test_run_and_evaluate_write_rerun_recordings_that_read_back(tmp_path, capsys, spawn):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "run.rrd"
    code = main(
        ["run", "--episodes", "1", "--no-realtime", "--no-server", "--seed", "3", "--record", str(rrd)]
    )
    out = capsys.readouterr().out
    assert code == 0 and f"recording: {rrd}:" in out and "dropped" not in out
    rows: dict[str, int] = {}
    for chunk in RrdReader(rrd).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    steps = rows.get("/episode_0/command/shield/joint0", 0)
    assert steps > 20
    assert rows["/episode_0/world/hazard/estimate"] == rows["/episode_0/world/guards"] == steps
    assert rows["/episode_0/h/gripper"] == steps and rows["/episode_0/world/hazard/true"] == steps
    assert rows["/episode_0/world/camera/image/rgb"] >= steps // 5
    assert "/episode_0/world/camera/image/depth" in rows and "/episode_0/outcome" in rows
    # evaluate forks its workers: in its own process, as a user runs it (this one holds rerun's threads)
    cmd = [sys.executable, "-m", "edge_runtime.app.cli", "evaluate", "--episodes", "1", "--conditions"]
    cmd += ["stationary", "--configs", "deployed", "--workers", "1", "--record", str(tmp_path / "eval")]
    proc = spawn(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    (one,) = (tmp_path / "eval").glob("*.rrd")
    assert one.name == "deployed_stationary_0000.rrd"
    assert any(c.entity_path.endswith("/h/gripper") for c in RrdReader(one).stream())


def test_calibrate_without_hardware_exits_2(capsys):
    assert main(["calibrate", "extrinsics"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/dev/ttyACM0" in err[0] and "no RealSense with serial" in err[0]


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert main(["run", "--episodes", "0"]) == 2
    bad = tmp_path / "m.yaml"
    bad.write_text(
        "workloads: {policy: {device: CPU, cadence: chunk}, barrier: {device: TPU, cadence: step}}\n"
    )
    assert main(["run", "--device-map", str(bad)]) == 2
    assert "workloads.barrier.device" in capsys.readouterr().err


def test_recording_options_that_cannot_run_are_refused_before_anything_starts(tmp_path, capsys, monkeypatch):
    """Both recorders at once, or either on the real rig: one line, exit 2, and no session (no
    render process, no hardware opened) was started to be left behind."""
    import edge_runtime.app.runner as runner

    started = []
    monkeypatch.setattr(runner, "Session", lambda *a, **k: started.append(a))
    both = ["run", "--dataset", str(tmp_path / "d"), "--record", str(tmp_path / "r.rrd")]
    assert main(both) == 2
    assert "choose one" in capsys.readouterr().err
    rig = ["run", "--device-map", str(DEVICE_MAPS_DIR / "so101-d455.yaml")]
    for flag, value in (("--record", "r.rrd"), ("--dataset", "d")):
        assert main([*rig, flag, str(tmp_path / value)]) == 2
        assert f"{flag} covers simulated episodes only" in capsys.readouterr().err
    assert started == []


def _start_run(spawn, log_dir, *args: str, **popen) -> tuple[subprocess.Popen, str]:
    """`edge-runtime run` in a child (token t0k, any free port); returns it and its status URL."""
    env = {**os.environ, "EDGE_RUNTIME_TOKEN": "t0k"}
    cmd = [
        sys.executable,
        "-m",
        "edge_runtime.app.cli",
        "run",
        "--port",
        "0",
        "--log-dir",
        str(log_dir),
        *args,
    ]
    proc = spawn(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **popen)
    t_end = time.time() + 120
    while time.time() < t_end:
        line = proc.stdout.readline()
        if line.startswith("status: "):
            return proc, line.split()[1]
        if not line and proc.poll() is not None:
            break
    proc.kill()  # before reading its stderr to the end
    raise AssertionError(f"the status server did not come up: {proc.communicate(timeout=30)[1][-2000:]}")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_and_sigterm_stop_cleanly_with_summary(tmp_path, spawn, sig, code):
    proc, url = _start_run(spawn, tmp_path, "--episodes", "50")
    deadline = time.time() + 180  # a loaded machine makes the first scene slowly
    steps = 0
    while time.time() < deadline and steps <= 20:
        steps = json.loads(urllib.request.urlopen(url + "status").read())["counters"]["steps"]
        time.sleep(0.2)
    assert steps > 20, "the run never stepped"
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    why = "interrupted (Ctrl-C)" if sig == signal.SIGINT else "signal SIGTERM"
    assert f"episodes 1 of 50 (ended early: {why})" in out and "barrier" in out  # the cut episode counted
    assert "Traceback" not in err
    log = json.loads(next(tmp_path.glob("*/episode_*.json")).read_text())
    assert log["interrupted"] and 20 < log["steps"] < 160


def test_halt_holds_the_arm_until_resume():
    from edge_runtime.app.session import Session
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map

    run = Session(load_device_map(DEVICE_MAPS_DIR / "sim.yaml"), False, 0, None)
    from edge_runtime.bench.scenes import make_episode

    horizon = make_episode(0, 2).horizon_steps  # run's episode 1 is key 2
    run.request_halt()
    run.run_episode(1)
    c = run.tel.counters
    assert c["holds"] == c["steps"] == horizon and run.tel.state == "halted"  # held to the end
    run.request_resume()
    run.run_episode(1)
    assert run.tel.counters["holds"] == horizon and run.tel.counters["steps"] > horizon


def test_a_stop_sent_while_the_next_episode_resets_is_not_lost(monkeypatch):
    """The stop arrives after the episode has read the run's halt state and before its loop exists
    (during reset-time perception): the loop still holds the arm at every step."""
    from edge_runtime.app.session import Session
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map

    run = Session(load_device_map(DEVICE_MAPS_DIR / "sim.yaml"), False, 0, None)
    driver = run.driver
    perceive = driver.perceive

    def stop_during_reset(*a, **k):
        run.request_halt()  # what POST /control/stop does, from the server's thread
        return perceive(*a, **k)

    monkeypatch.setattr(driver, "perceive", stop_during_reset)
    summary = run.run_episode(0)
    c = run.tel.counters
    assert c["holds"] == c["steps"] == summary["steps"] > 0 and not summary["success"]


def test_a_stop_signal_is_a_flag_read_by_the_loop_not_an_exception_raised_into_it():
    """The first Ctrl-C calls the run's end (nothing is raised wherever the main thread happens to
    be: a half-read planner answer once held a run past its shutdown); a second forces a
    KeyboardInterrupt; during the clean-up signals are ignored."""
    from edge_runtime.app.runner import stop_signals_end_run

    ended: list[int] = []
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with stop_signals_end_run(lambda: ended.append(1)) as got:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0)  # the handler runs between bytecodes of the main thread
        assert ended == [1] and got["signum"] == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(100):
                time.sleep(0.001)
        got["closing"] = True
        os.kill(os.getpid(), signal.SIGHUP)
        time.sleep(0)
    assert ended == [1]
    assert {sig: signal.getsignal(sig) for sig in before} == before  # the handlers are restored


@pytest.mark.parametrize("phase", ["mid-episode", "during the reset"])
def test_a_stop_signal_ends_the_episode_at_the_next_step_and_logs_it_interrupted(monkeypatch, phase):
    from edge_runtime.app.session import Session
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map

    run = Session(load_device_map(DEVICE_MAPS_DIR / "sim.yaml"), False, 0, None)
    if phase == "mid-episode":
        tel_step = run.tel.step

        def step(*a, **k):
            tel_step(*a, **k)
            if run.tel.counters["steps"] == 30:
                run.request_end()  # what the signal handler does, between two steps

        monkeypatch.setattr(run.tel, "step", step)
    else:
        perceive = run.driver.perceive

        def end_during_reset(*a, **k):
            run.request_end()
            return perceive(*a, **k)

        monkeypatch.setattr(run.driver, "perceive", end_during_reset)
    with pytest.raises(KeyboardInterrupt):
        run.run_episode(0)
    summary = run.summaries[-1]
    assert summary["interrupted"] and not summary["success"]
    assert summary["steps"] == (30 if phase == "mid-episode" else 0)
    assert run.stop_event.is_set()  # and the run ends after this episode


def test_a_run_under_a_1024_file_limit_survives_1100_half_sent_requests(tmp_path, spawn):
    """1100 clients each send half a request head and wait. The run holds at most its connection
    cap of them (it closes the longest idle to let a new one in), so the stop is answered, the next
    episode still opens its files, and the run ends as usual on Ctrl-C.

    The flood takes as long as the kernel's SYN retries make it (a full accept queue drops a SYN
    for a second), so the run is given more episodes than it can finish meanwhile and is ended by
    a signal once an episode has ended after the flood; a run that ended on its own first would
    leave nothing listening."""
    import resource
    import socket

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 1400:
        pytest.skip(f"this process may open at most {hard} files; the test holds 1100 sockets")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(4096, hard)), hard))

    def limit_1024() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))

    proc, url = _start_run(spawn, tmp_path, "--episodes", "200", "--serve-after", "0", preexec_fn=limit_1024)
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    idle = []

    def status() -> dict:
        return json.loads(urllib.request.urlopen(url + "status", timeout=30).read())

    try:
        for i in range(1100):
            try:
                sock = socket.create_connection(("127.0.0.1", port), timeout=30)
            except ConnectionRefusedError:
                raise AssertionError(
                    f"connection {i} refused; the run's exit status: {proc.poll()}"
                ) from None
            sock.sendall(b"GET /status HTTP/1.1\r\nHost: x\r\n")  # and nothing more
            idle.append(sock)

        def control(action: str) -> tuple[bytes, float]:
            t = time.monotonic()
            req = urllib.request.Request(
                url + f"control/{action}", method="POST", headers={"Authorization": "Bearer t0k"}
            )
            with urllib.request.urlopen(req, timeout=30) as answer:
                return answer.read(), time.monotonic() - t

        body, stop_s = control("stop")
        assert json.loads(body)["ok"] and stop_s < 5.0, f"the stop took {stop_s:.2f} s"
        assert status()["state"] == "halted"
        control("resume")
        ended = status()["counters"]["episodes"]
        deadline = time.monotonic() + 240  # the held episode runs to its horizon, then one more
        while time.monotonic() < deadline and status()["counters"]["episodes"] < ended + 2:
            assert proc.poll() is None, proc.communicate(timeout=30)[1][-2000:]
            time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        for sock in idle:
            sock.close()
    # No descriptor ran out: no traceback, no EMFILE, no MJCF that failed to load. The run ends as
    # usual; on a starved machine its renderer may miss its 10 s deadline, which ends the run
    # safely with one line (exit 1), and that is not what this test is about.
    assert "Traceback" not in err and "Too many open files" not in err and len(err.splitlines()) < 20, err[
        -2000:
    ]
    starved = proc.returncode == 1 and "CameraStopped" in err and "no frame within" in err
    assert proc.returncode == 130 or starved, err[-2000:]
    if not starved:
        done = int(re.search(r"episodes (\d+) of 200 \(ended early: interrupted", out).group(1))
        assert done >= ended + 2 and len(list(tmp_path.glob("*/episode_*.json"))) >= done


@pytest.mark.parametrize("phase", ["mid-episode", "during a planned detour"])
def test_a_stop_mid_episode_or_during_a_detour_holds_every_later_step(monkeypatch, phase):
    """Key 1 stalls and plans a way around; the stop comes at step 15, or when its plan is ready
    and the arm is about to follow it. Every step after the stop is a hold."""
    from edge_runtime.app.session import Session
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map

    run = Session(load_device_map(DEVICE_MAPS_DIR / "sim.yaml"), False, 0, None)
    tel = run.tel
    at: dict[str, int] = {}
    step, event = tel.step, tel.event

    def stop_now() -> None:
        if not at:
            run.request_halt()
            at.update(steps=tel.counters["steps"], holds=tel.counters["holds"])

    def counting_step(*a, **k):
        step(*a, **k)
        if phase == "mid-episode" and tel.counters["steps"] == 15:
            stop_now()

    def watching_event(kind, workload, detail):
        event(kind, workload, detail)
        if phase != "mid-episode" and kind == "plan" and "tuck" not in detail:
            stop_now()

    monkeypatch.setattr(tel, "step", counting_step)
    monkeypatch.setattr(tel, "event", watching_event)
    summary = run.run_episode(1)
    c = tel.counters
    assert at, f"the {phase} stop never came"
    assert c["steps"] > at["steps"] + 10 and not summary["success"]
    assert c["holds"] - at["holds"] >= c["steps"] - at["steps"] - 1  # the step under way may finish


def test_the_startup_figure_does_not_count_what_a_shell_ran_before_exec():
    """`bash -c 'sleep; exec edge-runtime ...'` keeps the shell's process and its start time: the
    figure starts at the package's import, so the shell's sleep is not counted as imports."""
    snippet = (
        "import time; from edge_runtime.app.runner import launch_seconds; "
        "print(launch_seconds(time.time(), 'edge-runtime'), launch_seconds(time.time(), 'python'))"
    )
    proc = subprocess.run(
        ["bash", "-c", f'sleep 8; exec "{sys.executable}" -c "{snippet}"'],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    program, library = map(float, proc.stdout.split())
    assert 0 < program < 8  # the imports, not the shell's 8 s before them
    assert 0 <= library < program  # as a library: from main's call only

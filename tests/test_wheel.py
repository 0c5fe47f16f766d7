"""The wheel as a user installs it: built from the checkout's files, installed into a fresh venv
outside the repo from a lock (hashes checked).

- A laptop or simulator machine (``requirements-run.lock``): ``umarm up sim`` from a folder
  that is not the checkout runs the simulated arm: its deploy files come from the package
  itself, and a ``state/joints`` sample arrives.
- The onboard computer (``requirements-onboard.lock``: no MuJoCo, no rerun): ``umarm up
  wearable-sim --host onboard`` runs the onboard nodes from outside the checkout, with mutual
  TLS on its router, while the simulator (from the checkout's venv, which has MuJoCo) stands in
  for the arm's hardware; a ``state/joints`` sample arrives and every onboard node reports.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import REPO, free_port

pytestmark = pytest.mark.slow


def _sources(dst: Path) -> Path:
    """The checkout's files (tracked and new, not ignored) copied to ``dst``, symlinks kept."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                           capture_output=True, check=True).stdout.split(b"\0")
    for f in filter(None, files):
        rel = f.decode()
        src, out = REPO / rel, dst / rel
        if not src.exists() and not src.is_symlink():
            continue           # deleted in the work tree
        out.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            out.symlink_to(os.readlink(src))
        else:
            shutil.copy2(src, out)
    return dst


def _free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = _sources(tmp / "src")
    dist = tmp / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(dist), str(src)], check=True, capture_output=True)
    (whl,) = dist.glob("umarm-*.whl")
    return whl


def _install(venv: Path, lock: str, wheel: Path) -> Path:
    # no pip of its own (bootstrapping one is 5 s of CPU): this venv's pip installs into it
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(py)]
    for args in (["--require-hashes", "--no-deps", "-r", str(REPO / lock)], ["--no-deps", str(wheel)]):
        # no bytecode: compiling every installed module is a fifth of the install and tests nothing
        r = subprocess.run([*pip, "install", "-q", "--no-compile", *args], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([*pip, "check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout
    return py


@pytest.fixture(scope="module")
def venvs(tmp_path_factory, wheel):
    """Both installs at once (each is mostly unpacking and waiting on the disk: together they
    take little more than the larger alone): lock name -> a future of the venv's python."""
    from concurrent.futures import ThreadPoolExecutor

    tmp = tmp_path_factory.mktemp("venvs")
    pool = ThreadPoolExecutor(2)
    futures = {lock: pool.submit(_install, tmp / name, lock, wheel)
               for lock, name in (("requirements-run.lock", "venv"),
                                  ("requirements-onboard.lock", "onboard-venv"))}
    yield futures
    pool.shutdown(wait=True)


@pytest.mark.timeout(600)
def test_the_wheel_installed_outside_the_checkout_runs_up_sim(tmp_path, venvs):
    # The shipped sim profile's fixed ports (Motive 1510/1511, the viewer's 9876) must be free:
    # a user's running `umarm up sim` would make this test meaningless, so say so.
    busy = [f"{p}/{n}" for p, k, n in ((1510, socket.SOCK_DGRAM, "udp"), (1511, socket.SOCK_DGRAM, "udp"),
                                       (9876, socket.SOCK_STREAM, "tcp")) if not _free(p, k)]
    assert not busy, f"ports of the sim profile are in use here ({busy}): stop `umarm up sim` first"
    py = venvs["requirements-run.lock"].result()
    venv = py.parent.parent

    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "UMARM_DEPLOY")}
    where = subprocess.run([str(py), "-c", "from nodes.config import deploy_dir; print(deploy_dir())"],
                           cwd=run_dir, env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(where).is_relative_to(venv), f"deploy/ found at {where}, not in the installed package"

    port = free_port()
    proc = subprocess.Popen([str(venv / "bin" / "umarm"), "up", "sim", "--router", f"tcp/127.0.0.1:{port}"],
                            cwd=run_dir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True)
    reader.start()
    import zenoh

    got: list[float] = []
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", '{"router": -1, "peer": -1, "client": -1}')
    session = None
    try:
        deadline = time.monotonic() + 60
        while session is None and time.monotonic() < deadline and proc.poll() is None:
            if any("starting sim" in x for x in lines):
                session = zenoh.open(conf)
            else:
                time.sleep(0.1)
        assert session is not None, "".join(lines[-40:])
        sub = session.declare_subscriber("umarm/sim/state/joints", lambda s: got.append(time.monotonic()))
        t_up = time.monotonic()
        while not got and time.monotonic() - t_up < 45 and proc.poll() is None:
            time.sleep(0.1)
        assert got, "no state/joints sample from the installed wheel:\n" + "".join(lines[-60:])
        # the loop's stream at rate (the first samples come before the estimator has settled)
        while len(got) <= 100 and time.monotonic() - t_up < 15 and proc.poll() is None:
            time.sleep(0.1)
        assert proc.poll() is None, "".join(lines[-60:])
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        reader.join(5)
    out = "".join(lines)
    assert proc.returncode == 0, out[-4000:]
    assert "FATAL" not in out and "Traceback" not in out, out[-4000:]
    assert len(got) > 100, len(got)   # 120 Hz state, not a trickle


@pytest.mark.timeout(600)
def test_the_onboard_install_runs_the_wearable_onboard_host(tmp_path, venvs):
    from nodes.certs import init_ca, issue

    py = venvs["requirements-onboard.lock"].result()
    venv = py.parent.parent
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "UMARM_DEPLOY")}
    missing = subprocess.run([str(py), "-c", "import importlib.util as u; print([m for m in "
                              "('mujoco', 'rerun', 'scipy') if u.find_spec(m)])"],
                             capture_output=True, text=True, env=env, cwd=tmp_path).stdout.strip()
    assert missing == "[]", f"the onboard install carries {missing}"
    installed = subprocess.run([str(py), "-c", "from nodes.config import deploy_dir; print(deploy_dir())"],
                               cwd=tmp_path, env=env, capture_output=True, text=True,
                               check=True).stdout.strip()
    tls = tmp_path / "tls"
    init_ca(tls)
    issue(tls, "umarm-onboard", kind="host", ips=["127.0.0.1"])
    issue(tls, "umarm-laptop", kind="host", ips=["127.0.0.1"])
    router, tls_port = free_port(), free_port()
    cmd_port, data_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    prof = tmp_path / "onboard.toml"
    prof.write_text(f'''extends = "{Path(installed) / "profiles" / "wearable-sim.toml"}"
[hosts.onboard]
router = "tcp/127.0.0.1:{router}"
listen = ["tls/127.0.0.1:{tls_port}"]
[hosts.onboard.tls]
ca = "{tls / "ca.pem"}"
cert = "{tls / "umarm-onboard.pem"}"
key = "{tls / "umarm-onboard-key.pem"}"
[hosts.laptop]
connect = ["tls/127.0.0.1:{tls_port}"]
[hosts.laptop.tls]
ca = "{tls / "ca.pem"}"
cert = "{tls / "umarm-laptop.pem"}"
key = "{tls / "umarm-laptop-key.pem"}"
[nodes.sim.params]
bus_link = "{tmp_path / "bus"}"
[nodes.sim.params.motive]
command_port = {cmd_port}
data_port = {data_port}
[nodes.bridge.params]
port = "pty://{tmp_path / "bus"}?baud=115200"
[nodes.estimator.params.natnet]
command_port = {cmd_port}
data_port = {data_port}
[nodes.mission.params]
results_dir = "{tmp_path / "results"}"
''')
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    onboard = ["bridge", "estimator", "controller", "ik", "mission"]
    up = subprocess.Popen([str(venv / "bin" / "umarm"), "up", str(prof), "--host", "onboard",
                           "--only", *onboard], cwd=run_dir, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(x) for x in up.stdout], daemon=True)
    reader.start()
    sim = None
    import zenoh

    from nodes.profile import load_profile

    got: list[float] = []
    nodes_seen: set[str] = set()
    session = None
    try:
        deadline = time.monotonic() + 60
        while not any("starting mission" in x for x in lines):
            assert time.monotonic() < deadline and up.poll() is None, "".join(lines[-40:])
            time.sleep(0.1)
        # the simulator stands in for the hardware: from the checkout's venv (it has MuJoCo)
        sim = subprocess.Popen([sys.executable, "-m", "nodes.cli", "run", "sim", "--profile", str(prof),
                                "--host", "onboard"], cwd=REPO, stdout=subprocess.DEVNULL,
                               stderr=subprocess.STDOUT)
        session = zenoh.open(load_profile(prof).zenoh_config("onboard", role="client"))
        sub = session.declare_subscriber("umarm/umarm/state/joints", lambda s: got.append(time.monotonic()))
        hsub = session.declare_subscriber("umarm/umarm/health/*",
                                          lambda s: nodes_seen.add(str(s.key_expr).rsplit("/", 1)[-1]))
        t0 = time.monotonic()
        while ((not got or not set(onboard) <= nodes_seen) and time.monotonic() - t0 < 60
               and up.poll() is None):
            time.sleep(0.1)
        assert got, "no state/joints from the onboard install:\n" + "".join(lines[-60:])
        assert set(onboard) <= nodes_seen, (nodes_seen, "".join(lines[-60:]))
        time.sleep(3.0)
        assert up.poll() is None, "".join(lines[-60:])
        sub.undeclare()
        hsub.undeclare()
    finally:
        if session is not None:
            session.close()
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
        if sim is not None:
            sim.terminate()
            sim.wait(20)
        reader.join(5)
    out = "".join(lines)
    assert up.returncode == 0, out[-4000:]
    assert "FATAL" not in out and "Traceback" not in out, out[-4000:]

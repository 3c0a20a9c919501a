"""Daemon configuration (declared schema, refusals) and access control (CurveZMQ) with real processes."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import zmq
import zmq.auth

from _daemon_helpers import REPO, Client, DaemonProcess, base_config, toml_text
from hil.rig import RigDaemon
from hil.rig.config import SCHEMA, DaemonConfigError, is_loopback_endpoint, load_daemon_config

EXAMPLE = REPO / "examples" / "rig.toml"
#: an unauthorised client waits this long for a reply that must not come, ms
UNAUTHORISED_WAIT_MS = 1500


def test_example_documents_every_key_and_loads():
    text = EXAMPLE.read_text()
    raw = tomllib.loads(text)
    for table, keys in SCHEMA.items():
        for key in keys:
            got = raw.get(key) if not table else raw.get(table, {}).get(key)
            assert got is not None or re.search(rf"^#?\s*{key}\s*=", text, re.M), f"{table}.{key} not in rig.toml"
    cfg = load_daemon_config(EXAMPLE)
    assert cfg["watchdog.timeout_periods"] >= 2


@pytest.mark.parametrize("raw, names", [
    ({"bogus": 1}, "'bogus'"),
    ({"watchdog": {"timeout": 5}}, "watchdog.timeout"),
    ({"watchdog": {"timeout_periods": 1}}, "watchdog.timeout_periods"),
    ({"watchdog": {"timeout_periods": 2.5}}, "watchdog.timeout_periods"),
    ({"overrun": {"policy": "explode"}}, "overrun.policy"),
    ({"overrun": {"budget_us": float("nan")}}, "overrun.budget_us"),
    ({"telemetry": {"rate_Hz": True}}, "telemetry.rate_Hz"),
    ({"endpoints": {"data": "udp://x"}}, "endpoints.data"),
    ({"endpoints": "tcp://127.0.0.1:1"}, "[endpoints]"),
    ({"scheduling": {"F_x_plausible_min_N": 10.0, "F_x_plausible_max_N": 5.0}}, "F_x_plausible_max_N"),
    ({"access": {"server_secret_key": "k"}}, "access"),
    ({"endpoints": {"command": "tcp://0.0.0.0:5599"}}, "endpoints.command"),
    ({"endpoints": {"telemetry": "tcp://192.0.2.2:*"}}, "endpoints.telemetry"),
    ({"endpoints": {"data": "tcp://10.1.2.3:5000"}}, "endpoints.data"),
    # issue 15: TCP command / e-stop endpoints need keys on loopback too, unless explicitly allowed
    ({"endpoints": {"command": "tcp://127.0.0.1:5599"}}, "allow_unauthenticated_loopback"),
    ({"endpoints": {"estop": "tcp://127.0.0.1:5598"}}, "endpoints.estop"),
    ({"actuator": {"u_limit_V": 20.0, "u_limit_max_V": 10.0}}, "actuator.u_limit_V"),
    ({"rig": {"Ts_s": 3600.0}}, "rig.Ts_s"),
    ({"rig": {"Ts_s": 1e-12}}, "rig.Ts_s"),
    ({"actuator": {"u_limit_max_V": 1e6}}, "actuator.u_limit_max_V"),
    ({"limits": {"max_states": 100000}}, "limits.max_states"),
    ({"sensor": {"y_plausible_max_V": 0.0}}, "sensor.y_plausible_max_V"),
])
def test_invalid_config_names_the_key(raw, names):
    with pytest.raises(DaemonConfigError) as exc:
        load_daemon_config(raw)
    assert names in str(exc.value) and "expected" in str(exc.value)


def test_loopback_classification():
    assert is_loopback_endpoint("tcp://127.0.0.1:5") and is_loopback_endpoint("tcp://[::1]:5")
    assert is_loopback_endpoint("ipc:///tmp/x") and is_loopback_endpoint("tcp://localhost:1")
    assert not is_loopback_endpoint("tcp://0.0.0.0:5") and not is_loopback_endpoint("tcp://eth0:5")


def test_process_refuses_non_loopback_bind_without_keys(tmp_path):
    cfg = base_config(tmp_path)
    cfg["endpoints"]["command"] = "tcp://0.0.0.0:*"
    (tmp_path / "rig.toml").write_text(toml_text(cfg))
    r = subprocess.run([sys.executable, "-m", "hil.rig", "--config", str(tmp_path / "rig.toml")],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "CurveZMQ" in r.stderr and "endpoints.command" in r.stderr, r.stderr


def _local_address() -> str | None:
    """An address of this machine's own interface (not 127.x): traffic to it stays on the machine."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
            addr = s.getsockname()[0]
    except OSError:
        return None
    return None if addr.startswith("127.") else addr


def test_curve_keys_admit_only_authorised_clients(tmp_path):
    addr = _local_address()
    if addr is None:
        pytest.skip("no non-loopback interface address on this machine")
    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    keys.mkdir()
    allowed.mkdir()
    _, server_secret = zmq.auth.create_certificates(keys, "server")
    zmq.auth.create_certificates(keys, "client")
    zmq.auth.create_certificates(keys, "intruder")
    (allowed / "client.key").write_bytes((keys / "client.key").read_bytes())
    os.chmod(server_secret, 0o600)  # zmq.auth writes 644; the daemon refuses a secret others can read
    with socket.socket() as s:
        s.bind((addr, 0))
        port = s.getsockname()[1]
    cfg = base_config(tmp_path, access={"server_secret_key": str(server_secret), "authorized_keys_dir": str(allowed)})
    cfg["endpoints"]["command"] = f"tcp://{addr}:{port}"
    d = DaemonProcess(tmp_path, cfg)  # not configured: no JIT needed for this test
    ctx = zmq.Context()
    try:
        server_pub, _ = zmq.auth.load_certificate(keys / "server.key")
        cpub, csec = zmq.auth.load_certificate(keys / "client.key_secret")
        ipub, isec = zmq.auth.load_certificate(keys / "intruder.key_secret")
        intruder = Client(ctx, d.ready["command"], curve=(ipub, isec, server_pub), timeout_ms=UNAUTHORISED_WAIT_MS)
        with pytest.raises(zmq.Again):
            intruder("estop")
        plain = Client(ctx, d.ready["command"], timeout_ms=UNAUTHORISED_WAIT_MS)  # no CurveZMQ at all
        with pytest.raises(zmq.Again):
            plain("estop")
        good = Client(ctx, d.ready["command"], curve=(cpub, csec, server_pub))
        assert good("status")["state"] == "unconfigured"  # the intruder's estop never arrived
        assert good("shutdown")["state"] == "finalized"
        assert d.proc.wait(20) == 0
    finally:
        d.kill()
        ctx.destroy(linger=0)  # closes every client socket too: term() would wait for them after a failure


def test_request_validation_in_process(tmp_path):
    """The dispatcher without sockets' timing: every invalid request names its problem, the state stays."""
    d = RigDaemon(base_config(tmp_path))
    cases = [(b"\xff\xfe", "UTF-8"), (b"{", "invalid JSON"), (b"[1]", "JSON object"), (b'{"cmd": 3}', '"cmd"'),
             (b'{"cmd": "fly"}', "unknown command"), (b'{"cmd": "status", "x": 1}', "unknown argument 'x'"),
             (b'{"cmd": "set", "u_limit_V": "1"}', "u_limit_V"), (b'{"cmd": "set", "u_limit_V": NaN}', "NaN"),
             (b'{"cmd": "set", "u_limit_V": true}', "u_limit_V"), (b'{"cmd": "load_controller"}', "missing"),
             (b'{"cmd": "activate"}', "not allowed in state 'unconfigured'"),
             (b'{"cmd": "record", "action": "start"}', "not allowed"), (b"[" * 100000, "JSON")]
    for raw, text in cases:
        r = d.handle_request(raw)
        assert r["ok"] is False and text in r["error"] and r["state"] == "unconfigured", (raw[:40], r)
    assert d.handle_request({"cmd": "status"})["ok"]
    d.shutdown()


def test_loopback_tcp_needs_the_explicit_flag_and_ipc_is_owner_only(tmp_path):
    """Issue 15 (access): tcp on loopback without keys only with the flag; ipc socket files are mode 600."""
    cfg = base_config(tmp_path)
    cfg["endpoints"]["command"] = "tcp://127.0.0.1:*"
    cfg["access"] = {"allow_unauthenticated_loopback": True}
    assert load_daemon_config(cfg)["endpoints.command"] == "tcp://127.0.0.1:*"
    d = RigDaemon(base_config(tmp_path)).start()
    try:
        for ep in (d.command_endpoint, d.estop_endpoint, d.telemetry_endpoint):
            mode = Path(ep[len("ipc://"):]).stat().st_mode & 0o777
            assert mode == 0o600, (ep, oct(mode))
    finally:
        d.shutdown()


@pytest.mark.parametrize("what", ["secret", "keys_dir"])
def test_key_files_open_to_others_are_refused(tmp_path, what):
    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    keys.mkdir()
    allowed.mkdir()
    _, server_secret = zmq.auth.create_certificates(keys, "server")
    zmq.auth.create_certificates(keys, "client")
    (allowed / "client.key").write_bytes((keys / "client.key").read_bytes())
    os.chmod(server_secret, 0o600)
    if what == "secret":
        os.chmod(server_secret, 0o666)
    else:
        allowed.chmod(0o777)
    cfg = base_config(tmp_path, access={"server_secret_key": str(server_secret), "authorized_keys_dir": str(allowed)})
    d = RigDaemon(cfg)
    with pytest.raises(DaemonConfigError) as exc:
        d.start()
    key = "access.server_secret_key" if what == "secret" else "access.authorized_keys_dir"
    assert key in str(exc.value) and "expected" in str(exc.value) and ("0o666" in str(exc.value)
                                                                       or "0o777" in str(exc.value))

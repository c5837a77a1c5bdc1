"""Remote serving across machines, on loopback: mutual TLS (lerobot-temporalflow-certs + --tls.*), the exposure
rule, and the faults the robot side must survive (server killed and restarted, slow, a reply that never comes).

Every server runs through its real console script (or, for the injected delay, the same ``main`` under a wrapper
that slows LeRobot's PolicyRunner.predict). Chunks are compared bitwise with a local PolicyRunner, as in
test_remote.py, whose loopback test holds plain TCP to the same reference: equal here means equal to TCP.

The behaviour on a fault is LeRobot's own remote engine's (lerobot/remote_inference/engine.py, single-use, "never
reconnect or resume after a fault"): when chunks stop, the robot plays what it holds, then the engine latches one
fault ("Action request deadline exceeded" / "action starvation grace expired"), dispatch stops and lerobot-rollout
holds the robot and ends. A restarted server is a new session with a new engine, whose history starts empty.
"""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_temporalflow.data.synthetic import HEAD
from lerobot_temporalflow.inference.loopback import (
    BIN,
    DEPLOYMENT,
    ENV,
    FPS,
    SEMANTICS,
    ServerProcess,
    engine_for,
    free_port,
    history_of,
    local_runner,
    robot_tls,
    run_episode,
    save_checkpoint,
    scene_frame,
    scene_steps,
    server_args,
    tls_server_args,
)
from tests.inference.test_remote import reference_chunk, remote_rollout_args, rollout

OFFSETS = (15, 8)


# Certificates ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """The lab's certificates through the console script, plus the hostile ones a test needs."""
    from lerobot_temporalflow.inference import certs

    out = tmp_path_factory.mktemp("tls") / "certs"
    res = subprocess.run([str(BIN / "lerobot-temporalflow-certs"), "--out", str(out), "--server-host", "127.0.0.1",
                          "--server-host", "localhost", "--robot", "robot"], capture_output=True, text=True, env=ENV,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    ca = certs.load_ca(out)
    long_ago = dt.datetime(2020, 1, 1, tzinfo=dt.timezone.utc)
    certs.write_pair(out, "expired", certs.issue(ca, "expired", server=False, not_before=long_ago,
                                                 not_after=long_ago + dt.timedelta(days=30)))
    certs.write_pair(out, "expired_server", certs.issue(ca, "127.0.0.1", hosts=["127.0.0.1"], server=True,
                                                        not_before=long_ago,
                                                        not_after=long_ago + dt.timedelta(days=30)))
    rogue = certs.make_ca("someone else's CA")
    certs.write_pair(out, "rogue_ca", rogue)
    certs.write_pair(out, "other_ca", certs.issue(rogue, "robot", server=False))
    certs.write_pair(out, "self_signed", self_signed_robot("robot"))
    return out


def self_signed_robot(name: str):
    """A client certificate issued by its own key (issuer = subject, no CA at all), otherwise as certs.issue makes
    a robot's."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    from lerobot_temporalflow.inference import certs

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=30))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(name)]), critical=False)
            .sign(key, hashes.SHA256()))
    return certs.Issued(key, cert)


def test_certs_cli_makes_a_verifiable_lab_and_never_overwrites(lab, tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    load = lambda name: x509.load_pem_x509_certificate((lab / name).read_bytes())  # noqa: E731
    ca, server, robot = load("ca.pem"), load("server.pem"), load("robot.pem")
    server.verify_directly_issued_by(ca)
    robot.verify_directly_issued_by(ca)
    for name in ("self_signed.pem", "other_ca.pem"):
        with pytest.raises(ValueError):
            load(name).verify_directly_issued_by(ca)
    self_signed = load("self_signed.pem")  # truly self-signed: its own issuer, its signature checks with its own key
    assert self_signed.issuer == self_signed.subject
    self_signed.verify_directly_issued_by(self_signed)
    assert load("other_ca.pem").issuer == load("rogue_ca.pem").subject != ca.subject
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    sans = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert sans.get_values_for_type(x509.DNSName) == ["localhost"]
    eku = lambda c: list(c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)  # noqa: E731
    assert eku(server) == [ExtendedKeyUsageOID.SERVER_AUTH] and eku(robot) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    for key in ("ca.key", "server.key", "robot.key"):
        assert (lab / key).stat().st_mode & 0o777 == 0o600, key
    assert (robot.not_valid_after_utc - robot.not_valid_before_utc).days == 365

    exe = str(BIN / "lerobot-temporalflow-certs")
    before = {p.name: p.read_bytes() for p in lab.iterdir()}
    res = subprocess.run([exe, "--out", str(lab), "--server-host", "x"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.startswith("lerobot-temporalflow-certs: error: ") and \
        "never overwritten" in res.stderr, res.stderr
    assert {p.name: p.read_bytes() for p in lab.iterdir()} == before  # nothing touched
    res = subprocess.run([exe, "--out", str(lab), "--add-robot", "arm2"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    load("arm2.pem").verify_directly_issued_by(ca)
    res = subprocess.run([exe, "--out", str(tmp_path / "new")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--server-host is required" in res.stderr
    assert not (tmp_path / "new").exists()


# Refusals before any socket opens -------------------------------------------------------------------------------
def _serve_fails(checkpoint, *extra, timeout=120) -> str:
    args = [a for a in server_args(checkpoint, 1) if not a.startswith("--zenoh")]
    res = subprocess.run([str(BIN / "lerobot-temporalflow-serve"), *args, *extra], capture_output=True, text=True,
                         env=ENV, timeout=timeout)
    assert res.returncode != 0, res.stdout + res.stderr
    assert "Policy server ready" not in res.stdout + res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("lerobot-temporalflow-serve: error: ")]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr[-3000:]
    return lines[0]


@pytest.fixture(scope="module")
def checkpoint(tiny_dataset, tmp_path_factory):
    return save_checkpoint(tiny_dataset.meta, tmp_path_factory.mktemp("remote_tls") / "pretrained_model")


def _refusal(checkpoint, *extra) -> str:
    """What the server's config + exposure rule refuse, in process (the console script's path: its main prints the
    same message as one line, checked twice below)."""
    import draccus

    from lerobot_temporalflow.inference.remote_server import TemporalFlowServerConfig, secure_transport
    from lerobot_temporalflow.inference.tls import tls_setup_cause

    args = [a for a in server_args(checkpoint, 1) if not a.startswith("--zenoh")]
    try:
        secure_transport(draccus.parse(TemporalFlowServerConfig, args=[*args, *extra]))
    except Exception as e:  # noqa: BLE001 - draccus wraps __post_init__'s error
        cause = tls_setup_cause(e)
        assert cause is not None, repr(e)
        return str(cause)
    raise AssertionError(f"{extra} was accepted")


def test_serve_refuses_a_network_endpoint_without_mutual_tls_and_bad_tls_files(checkpoint, lab):
    tls = [f"--tls.ca={lab / 'ca.pem'}", f"--tls.certificate={lab / 'server.pem'}",
           f"--tls.private_key={lab / 'server.key'}"]
    line = _serve_fails(checkpoint, "--zenoh.listen_endpoints=[tcp/0.0.0.0:7447]")  # the console script
    assert "refusing tcp/0.0.0.0:7447 without TLS" in line and "lerobot-temporalflow-certs" in line and \
        "--insecure" in line and "SSH tunnel" in line, line
    line = _serve_fails(checkpoint, f"--tls.ca={lab / 'nope.pem'}", *tls[1:])
    assert line == f"lerobot-temporalflow-serve: error: --tls.ca {lab / 'nope.pem'}: cannot read it (No such file or " \
                   "directory)", line
    msg = _refusal(checkpoint, *tls, "--tls.mutual=false", "--zenoh.listen_endpoints=[tls/10.0.0.5:7447]")
    assert "without client certificates (--tls.mutual=false)" in msg, msg
    msg = _refusal(checkpoint, *tls, "--zenoh.listen_endpoints=[tcp/127.0.0.1:7447]")
    assert "is plain tcp while TLS is configured" in msg, msg
    msg = _refusal(checkpoint, "--zenoh.listen_endpoints=[tls/127.0.0.1:7447]")
    assert "is TLS but no certificate is set" in msg, msg
    msg = _refusal(checkpoint, *tls[:2], f"--tls.private_key={lab / 'robot.key'}")
    assert msg == f"--tls.private_key {lab / 'robot.key'} is not the key of --tls.certificate {lab / 'server.pem'}"
    msg = _refusal(checkpoint, f"--tls.ca={lab / 'rogue_ca.pem'}", *tls[1:])
    assert f"is not signed by --tls.ca {lab / 'rogue_ca.pem'}" in msg, msg
    msg = _refusal(checkpoint, *tls[1:])
    assert msg.startswith("--tls.ca is required with TLS"), msg
    msg = _refusal(checkpoint, f"--tls.ca={lab / 'ca.pem'}", f"--tls.certificate={lab / 'expired_server.pem'}",
                   f"--tls.private_key={lab / 'expired_server.key'}")
    assert "expired_server.pem is valid from 2020-01-01" in msg, msg
    # the advice for a server certificate: a new lab (--add-robot signs robot certificates only)
    assert "a server certificate comes only with a new lab CA (--add-robot signs robot certificates only): " \
           "lerobot-temporalflow-certs --out <a new folder> --server-host" in msg, msg

    import draccus

    from lerobot_temporalflow.inference.remote_server import TemporalFlowServerConfig, secure_transport

    args = [a for a in server_args(checkpoint, 1) if not a.startswith("--zenoh")]
    served = secure_transport(draccus.parse(TemporalFlowServerConfig, args=[*args, *tls]))
    assert served.zenoh.listen_endpoints == ["tls/127.0.0.1:7447"]  # TLS flags alone: the loopback TLS default
    insecure = secure_transport(draccus.parse(TemporalFlowServerConfig, args=[
        *args, "--insecure", "--zenoh.listen_endpoints=[tcp/0.0.0.0:7447]"]))
    assert insecure.zenoh.listen_endpoints == ["tcp/0.0.0.0:7447"]  # the explicit opt-out


def test_bare_insecure_flag_parses_through_the_console_script(tmp_path):
    """`--insecure` as the refusal message and the docs spell it: the exposure rule is lifted (the warning), and the
    run goes on to load the checkpoint (absent here, so no socket ever opens on 0.0.0.0)."""
    args = [*(a for a in server_args(tmp_path / "absent", 1) if not a.startswith("--zenoh")),
            "--zenoh.listen_endpoints=[tcp/0.0.0.0:7447]"]
    res = subprocess.run([str(BIN / "lerobot-temporalflow-serve"), *args, "--insecure"], capture_output=True,
                         text=True, env=ENV, timeout=120)
    log = res.stdout + res.stderr
    assert "expected one argument" not in log and "refusing" not in log, log[-3000:]
    assert "--insecure: endpoints ['tcp/0.0.0.0:7447'] are served as given" in log, log[-3000:]
    assert res.returncode != 0 and "Policy server ready" not in log  # the absent checkpoint stops it


def test_exposure_rule_and_the_zenoh_file_the_flags_write(lab, tmp_path):
    import json

    import zenoh

    from lerobot_temporalflow.inference.tls import TLSConfig, TLSSetupError, check_endpoints, file_tls, \
        write_zenoh_config

    check_endpoints(["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1"], [], {}, insecure=False)
    check_endpoints(["tcp/0.0.0.0:7447"], ["tcp/router:7447"], {}, insecure=True)  # explicit opt-out
    with pytest.raises(TLSSetupError, match="refusing to connect to tcp/router:7447 without TLS"):
        check_endpoints([], ["tcp/router:7447"], {}, insecure=False)
    check_endpoints([], ["tls/router:7447"], {}, insecure=False)  # the router's TLS: --zenoh.config_file

    tls = TLSConfig(ca=str(lab / "ca.pem"), certificate=str(lab / "server.pem"), private_key=str(lab / "server.key"))
    tls.check("server", "--tls")
    path = write_zenoh_config(tls.zenoh_settings("server"), None, "--zenoh.config_file")
    got = file_tls(path)
    assert got == {"listen_certificate": str(lab / "server.pem"), "listen_private_key": str(lab / "server.key"),
                   "enable_mtls": True, "root_ca_certificate": str(lab / "ca.pem")}
    check_endpoints(["tls/0.0.0.0:7447"], [], got, insecure=False)  # mutual TLS: any address

    base = tmp_path / "acl.json5"  # a user's own file (an ACL, say): kept, TLS merged in
    base.write_text('{ access_control: { enabled: true, default_permission: "deny" } }')
    merged = zenoh.Config.from_file(write_zenoh_config(tls.zenoh_settings("server"), str(base), "--zenoh.config_file"))
    assert json.loads(merged.get_json("access_control/enabled")) is True
    assert json.loads(merged.get_json("transport/link/tls/enable_mtls")) is True
    clash = tmp_path / "clash.json5"
    clash.write_text('{ transport: { link: { tls: { listen_certificate: "/other.pem" } } } }')
    with pytest.raises(TLSSetupError, match=r"--zenoh.config_file .*clash.json5 sets transport/link/tls/"
                                            r"listen_certificate='/other.pem'.*give TLS in one place"):
        write_zenoh_config(tls.zenoh_settings("server"), str(clash), "--zenoh.config_file")


def test_robot_config_checks_its_tls_before_connecting(lab):
    from lerobot_temporalflow.inference.remote_client import TemporalFlowRemoteConfig
    from lerobot_temporalflow.inference.tls import TLSConfig, TLSSetupError

    kw = dict(deployment=DEPLOYMENT, semantics=SEMANTICS)
    with pytest.raises(TLSSetupError, match=r"--inference.endpoint=tls/gpu:7447 is TLS: pass --inference.tls.ca"):
        TemporalFlowRemoteConfig(endpoint="tls/gpu:7447", **kw)
    robot = TLSConfig(ca=str(lab / "ca.pem"), certificate=str(lab / "robot.pem"), private_key=str(lab / "robot.key"))
    with pytest.raises(TLSSetupError, match=r"--inference.tls.\* is set but --inference.endpoint=tcp/gpu:7447 is "
                                            r"plain tcp: use tls/gpu:<port>"):
        TemporalFlowRemoteConfig(endpoint="tcp/gpu:7447", tls=robot, **kw)
    expired = TLSConfig(ca=str(lab / "ca.pem"), certificate=str(lab / "expired.pem"),
                        private_key=str(lab / "expired.key"))
    with pytest.raises(TLSSetupError, match=r"--inference.tls.certificate .*expired.pem is valid from 2020-01-01.*"
                                            r"sign a new one with the same CA \(lerobot-temporalflow-certs --add-robot"):
        TemporalFlowRemoteConfig(endpoint="tls/gpu:7447", tls=expired, **kw)
    for name in ("self_signed", "other_ca"):  # refused before connecting, as the server would refuse them
        with pytest.raises(TLSSetupError, match=rf"{name}.pem is not signed by --inference.tls.ca .*ca.pem"):
            TemporalFlowRemoteConfig(endpoint="tls/gpu:7447", tls=robot_tls(lab, name), **kw)
    cfg = TemporalFlowRemoteConfig(endpoint="tls/gpu:7447", tls=robot, **kw)
    transport = cfg.for_transport()
    from lerobot_temporalflow.inference.tls import file_tls

    assert file_tls(transport.zenoh_config_path) == {
        "root_ca_certificate": str(lab / "ca.pem"), "connect_certificate": str(lab / "robot.pem"),
        "connect_private_key": str(lab / "robot.key"), "enable_mtls": True, "verify_name_on_connect": True}


# A TLS server on loopback -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tls_server(checkpoint, lab, tmp_path_factory):
    port = free_port()
    srv = ServerProcess([str(BIN / "lerobot-temporalflow-serve"),
                         *tls_server_args(checkpoint, lab, port, "--execution.idle_timeout_s=3")],
                        tmp_path_factory.mktemp("tls_server") / "server.log", f"tls/127.0.0.1:{port}")
    try:
        yield srv.wait_ready()
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def reference_runner(checkpoint):
    return local_runner(checkpoint)


def assert_chunks_are_the_local_ones(records, frames, reference_runner):
    assert records and None not in [tick for tick, _, _ in records], records
    for tick, sent, chunk in records:
        for key, value in history_of(frames, tick, OFFSETS).items():
            np.testing.assert_array_equal(sent[key], value, err_msg=f"tick {tick} {key}")
        assert torch.equal(chunk, reference_chunk(reference_runner, frames, tick, OFFSETS)), f"tick {tick}"


def hostile_connect(endpoint: str, zenoh_settings: dict | None) -> str:
    """LeRobot's own RemoteClient (not ours: its checks would refuse first) with hand-made Zenoh TLS settings;
    returns what the connection attempt raised."""
    from lerobot.inference import RemoteInferenceConfig
    from lerobot.remote_inference import RemoteClient

    from lerobot_temporalflow.inference.tls import write_zenoh_config

    path = write_zenoh_config(zenoh_settings, None, "test") if zenoh_settings is not None else None
    cfg = RemoteInferenceConfig(deployment=DEPLOYMENT, semantics=SEMANTICS, endpoint=endpoint,
                                zenoh_config_path=path, handshake_timeout_s=3.0)
    try:
        client = RemoteClient.connect(cfg)
    except (ConnectionError, TimeoutError) as e:
        return f"{type(e).__name__}: {e}"
    client.close()
    raise AssertionError(f"{endpoint} with {zenoh_settings} was let in")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_mutual_tls_rollout_gets_the_local_chunks_and_hostile_clients_are_refused(tls_server, lab, reference_runner):
    """A robot with its certificate runs an episode over tls/127.0.0.1; meanwhile a client with no certificate, a
    self-signed one, one signed by another CA, an expired one and plain TCP to the TLS port are each refused, and the
    robot's run is not disturbed: every chunk is bitwise the local one for its tick (what plain TCP gives,
    test_remote.py)."""
    from lerobot_temporalflow.inference.tls import TLSConfig

    port = tls_server.endpoint.rsplit(":", 1)[1]
    ca = str(lab / "ca.pem")
    hostile = {
        "no certificate": (tls_server.endpoint, {"root_ca_certificate": ca, "enable_mtls": False}),
        "self-signed": (tls_server.endpoint, {"root_ca_certificate": ca, "enable_mtls": True,
                                              "connect_certificate": str(lab / "self_signed.pem"),
                                              "connect_private_key": str(lab / "self_signed.key")}),
        "another CA's": (tls_server.endpoint, {"root_ca_certificate": ca, "enable_mtls": True,
                                               "connect_certificate": str(lab / "other_ca.pem"),
                                               "connect_private_key": str(lab / "other_ca.key")}),
        "expired": (tls_server.endpoint, {"root_ca_certificate": ca, "enable_mtls": True,
                                          "connect_certificate": str(lab / "expired.pem"),
                                          "connect_private_key": str(lab / "expired.key")}),
        "plain tcp": (f"tcp/127.0.0.1:{port}", None),
    }
    frames = [scene_frame(s) for s in scene_steps(60)]
    engine = engine_for(tls_server.endpoint, robot_tls(lab))
    refused, current = {}, {"tick": -1}

    def attack():
        while current["tick"] < 10:
            time.sleep(0.05)
        for name, (endpoint, settings) in hostile.items():
            refused[name] = hostile_connect(endpoint, settings)

    attacker = threading.Thread(target=attack, daemon=True)
    attacker.start()
    try:
        records, dispatched = run_episode(engine, frames, on_tick=lambda t: current.update(tick=t))
    finally:
        engine.stop()
        attacker.join(60)
    assert not engine.failed, engine.failure_traceback
    assert set(refused) == set(hostile), refused
    for name, error in refused.items():
        assert error.startswith("ConnectionError: Cannot open remote connection"), (name, error)
    assert dispatched and any(t >= 15 for t, _, _ in records), records
    assert_chunks_are_the_local_ones(records, frames, reference_runner)
    # our own client says what to check when the handshake is refused (here: a certificate of another CA)
    with pytest.raises(ConnectionError, match=r"Over TLS, a refused handshake looks the same: the host in "
                                              r"tls/127.0.0.1:\d+ must be one of the server certificate's names"):
        engine_for(tls_server.endpoint, TLSConfig(ca=str(lab / "rogue_ca.pem"),
                                                  certificate=str(lab / "other_ca.pem"),
                                                  private_key=str(lab / "other_ca.key")),
                   handshake_timeout_s=3.0)
    assert tls_server.alive()


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_lerobot_rollout_over_mutual_tls_as_the_readme_says(tls_server, lab, tmp_path):
    """The README's Deploy recipe, robot side, through lerobot-rollout: --inference.tls.* and a tls/ endpoint."""
    rc, log = rollout([*remote_rollout_args(tls_server.endpoint, "temporalflow_remote"), "--duration=5",
                       f"--inference.tls.ca={lab / 'ca.pem'}", f"--inference.tls.certificate={lab / 'robot.pem'}",
                       f"--inference.tls.private_key={lab / 'robot.key'}"], tmp_path)
    assert rc == 0, log[-5000:]
    assert "Remote rollout admitted" in log and "tick 15 is the first with full history" in log, log[-5000:]


# Faults -----------------------------------------------------------------------------------------------------------
# refill 2 s of the 3.2 s horizon: slack for a loaded CI box before the fault (as test_remote.remote_rollout_args)
FAULT_TIMEOUTS = dict(action_timeout_s=8.0, action_starvation_grace_s=3.0, startup_timeout_s=120.0,
                      refill_seconds=2.0)
FAULT_BOUND_S = 8.0 + 16 / FPS + 3.0 + 5  # action timeout, or the buffered chunk played out + the grace; + slack


def assert_motion_revoked(engine):
    """After the fault: no dispatch, no action, whatever the robot keeps submitting."""
    for t in range(5):
        engine.submit_observation({k: v.copy() for k, v in scene_frame(100 + t).items()})
        assert not engine.dispatch_allowed() and engine.get_action(None) is None
        time.sleep(1 / FPS)


SLOW_SERVER = """
import sys, time
from lerobot.inference.policy_runner import PolicyRunner
delay, _predict = float(sys.argv[1]), PolicyRunner.predict
def slow_predict(self, *args, **kwargs):  # the injected delay: every chunk takes `delay` seconds longer
    time.sleep(delay)
    return _predict(self, *args, **kwargs)
PolicyRunner.predict = slow_predict
sys.argv = ["lerobot-temporalflow-serve", *sys.argv[2:]]
from lerobot_temporalflow.inference.remote_server import main
main()
"""
# The injected delay must leave the whole turnaround (delay + inference) well inside the horizon (16 actions at 5 Hz =
# 3.2 s): in chunk mode LeRobot's client asks for delay = ceil(turnaround / tick) steps (execution.estimate_delay,
# unbounded) and the server refuses any delay past prediction_steps ("Invalid RTC delay"). CI measured 3.8 s turnaround
# with 1.2 s injected on a loaded 2-core box; 0.4 s still makes every chunk late (> 1 tick) with 2.8 s of headroom.
SLOW_S = 0.4


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_server_killed_then_restarted_slow(checkpoint, lab, reference_runner, tmp_path):
    """1. kill -9 the server at tick 25: the robot never acts on a chunk afterwards, and the engine latches one
    fault within the action timeout (or the buffered chunk played out plus the starvation grace).
    2. The server restarted, SLOW_S slower per chunk (the injected delay): a new session whose first request carries
    only the new episode (all history padded, the new first frame); the robot keeps going and every chunk is the
    local one for the tick it was asked at (late chunks are merged aligned, never replayed from their start).
    With slack (FAULT_TIMEOUTS, a 10 s grace): this test pins the history and the chunks; the faults at LeRobot's
    defaults are test_faults_at_lerobots_defaults_follow_the_turnaround_rule."""
    port = free_port()
    args = tls_server_args(checkpoint, lab, port, "--execution.idle_timeout_s=3")
    srv = ServerProcess([str(BIN / "lerobot-temporalflow-serve"), *args], tmp_path / "server1.log",
                        f"tls/127.0.0.1:{port}").wait_ready()
    frames = [scene_frame(s) for s in scene_steps(40)]
    engine = engine_for(srv.endpoint, robot_tls(lab), **FAULT_TIMEOUTS)
    killed = {}

    def kill_at(t):
        if t == 25 and not killed:
            os.kill(srv.proc.pid, signal.SIGKILL)
            killed["at"], killed["time"] = t, time.monotonic()

    try:
        records, _ = run_episode(engine, frames, on_tick=kill_at, until_failed=True, max_s=90)
        assert killed, f"the engine failed before the kill: {engine.failure_traceback}"
        failed_after = time.monotonic() - killed["time"]
        assert engine.failed, "the engine kept going without a server"
        assert failed_after < FAULT_BOUND_S, (failed_after, engine.failure_traceback)
        assert any(word in engine.failure_traceback for word in ("deadline", "exhausted", "timed out", "Timeout")), \
            engine.failure_traceback
        assert_motion_revoked(engine)
    finally:
        engine.stop()
        srv.stop()
    assert [t for t, _, _ in records if t > killed["at"]] == []  # nothing was answered after the kill
    assert_chunks_are_the_local_ones(records, frames, reference_runner)

    srv = ServerProcess([sys.executable, "-c", SLOW_SERVER, str(SLOW_S), *args], tmp_path / "server2.log",
                        f"tls/127.0.0.1:{port}").wait_ready()
    try:
        episode2 = [scene_frame(s) for s in scene_steps(60)[20:60]]  # another episode: other frames from tick 0
        engine = engine_for(srv.endpoint, robot_tls(lab), refill_seconds=2.0, action_starvation_grace_s=10.0)
        accepts = record_accepts(engine)
        try:
            records, dispatched = run_episode(engine, episode2)
        finally:
            engine.stop()
        assert not engine.failed, engine.failure_traceback
        # the delay is real: merged chunks arrived with their first actions already past (trimmed, aligned)
        assert any(m["trimmed_actions"] > 0 for _, m in accepts[1:]), accepts
        assert len(records) >= 3 and dispatched, (records, dispatched)
        tick0, sent0, _ = records[0]
        assert tick0 == 0 and sent0[f"{HEAD}.history_is_pad"].tolist() == [True, True]
        for rho in OFFSETS:  # the new episode's first frame, never a frame of the killed one
            np.testing.assert_array_equal(sent0[f"{HEAD}.history.{rho}"], episode2[0][HEAD])
        assert_chunks_are_the_local_ones(records, episode2, reference_runner)
    finally:
        srv.stop()


# Faults at LeRobot's defaults -------------------------------------------------------------------------------------
# One server whose every chunk is slowed by the seconds written in a file (read at each call), so one start serves
# every case. The robot side runs LeRobot's RemoteInferenceConfig defaults for everything that decides a fault
# (refill_seconds 0.5, action_starvation_grace_s 1.0, action_timeout_s 5.0, max_observation_age_s 5.0); only the
# connection start-up (startup/handshake timeouts) keeps slack for a loaded box.
DELAYED_SERVER = """
import sys, time
from pathlib import Path
from lerobot.inference.policy_runner import PolicyRunner
delay_file, _predict = Path(sys.argv[1]), PolicyRunner.predict
def delayed_predict(self, *args, **kwargs):  # the injected delay, as the file says at this call
    time.sleep(float(delay_file.read_text() or 0))
    return _predict(self, *args, **kwargs)
PolicyRunner.predict = delayed_predict
sys.argv = ["lerobot-temporalflow-serve", *sys.argv[2:]]
from lerobot_temporalflow.inference.remote_server import main
main()
"""
SLOW_FAULTS = ("Active motion buffer exhausted: action starvation grace expired",
               "Dispatched action source observation is too old",
               # ran dry too, and the request in flight passed action_timeout_s first: a turnaround over 5 s, which
               # a 2-core box under four processes reached (5.3 s for the 2.0 s delay)
               "Action request deadline exceeded while waiting for fresh actions")
HORIZON_S, TICK_S = 16 / FPS, 1 / FPS  # n_action_steps=16 at 5 Hz: 3.2 s; one control tick 0.2 s


def lerobot_defaults() -> dict:
    from dataclasses import fields

    from lerobot.inference import RemoteInferenceConfig

    names = ("refill_seconds", "action_starvation_grace_s", "action_timeout_s", "max_observation_age_s")
    return {f.name: f.default for f in fields(RemoteInferenceConfig) if f.name in names}


def record_accepts(engine) -> list[tuple[float, dict]]:
    """(turnaround, LeRobot's last_accept: trimmed_actions / usable_actions) of every chunk the runtime merges."""
    seen, accept = [], engine.runtime.accept

    def recording(request, chunk, **kwargs):
        accepted = accept(request, chunk, **kwargs)
        seen.append((engine.runtime.clock() - request.submitted_at, dict(engine.runtime.last_accept)))
        return accepted

    engine.runtime.accept = recording
    return seen


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_faults_at_lerobots_defaults_follow_the_turnaround_rule(checkpoint, lab, tmp_path):
    """The rule docs/deploy.md states: a chunk asked at tick t arrives a turnaround T later with its first T/tick
    actions already past (trimmed), so it leaves horizon - T usable; the next request leaves only when it arrives, so
    the robot keeps going while horizon - T >= T (about T <= 1.5 s of a 3.2 s horizon), and otherwise runs dry and
    faults once the starvation grace (1 s) passes without a chunk.
    1. +0.6 s per chunk: keeps going; every merged chunk has usable = 16 - trimmed, trimmed = the ticks of its T.
    2. +2.0 s per chunk: T > horizon / 2: one fault (ran dry: 'action starvation grace expired', or the request's
       deadline while dry, or an action older than max_observation_age_s), no action after it.
    3. A reply that never comes (SIGSTOP with a chunk in flight): the fault comes when the buffered actions are
       played plus the starvation grace, long before action_timeout_s.
    4. lerobot-rollout, server killed: ends with one of the three messages docs/deploy.md lists."""
    defaults = lerobot_defaults()
    assert defaults == {"refill_seconds": 0.5, "max_observation_age_s": 5.0, "action_timeout_s": 5.0,
                        "action_starvation_grace_s": 1.0}, defaults  # the figures the docs quote
    grace, timeout = defaults["action_starvation_grace_s"], defaults["action_timeout_s"]
    delay = tmp_path / "delay_s"
    delay.write_text("0.6")
    port = free_port()
    srv = ServerProcess([sys.executable, "-c", DELAYED_SERVER, str(delay),
                         *tls_server_args(checkpoint, lab, port, "--execution.idle_timeout_s=3")],
                        tmp_path / "server.log", f"tls/127.0.0.1:{port}").wait_ready()
    frames = [scene_frame(s) for s in scene_steps(60)]
    try:
        engine = engine_for(srv.endpoint, robot_tls(lab), **defaults)
        accepts = record_accepts(engine)
        try:
            run_episode(engine, frames, until_failed=True, max_s=12)
        finally:
            engine.stop()
        assert not engine.failed, engine.failure_traceback
        warm = accepts[1:]  # the first is the cold start (nothing to trim)
        assert len(warm) >= 2, accepts
        print("+0.6 s per chunk: (turnaround s, trimmed, usable)",
              [(round(t, 2), m["trimmed_actions"], m["usable_actions"]) for t, m in warm])
        for turnaround, merged in warm:
            assert merged["usable_actions"] == 16 - merged["trimmed_actions"], merged
            assert merged["trimmed_actions"] <= turnaround / TICK_S + 1, (turnaround, merged)
            assert turnaround <= (HORIZON_S - TICK_S) / 2, (turnaround, merged)  # inside the rule

        delay.write_text("2.0")
        time.sleep(3.5)  # the server's presence grace (idle_timeout_s=3) releases the closed session
        engine = engine_for(srv.endpoint, robot_tls(lab), **defaults)
        accepts = record_accepts(engine)
        try:
            _, dispatched = run_episode(engine, frames, until_failed=True, max_s=40)
            assert engine.failed, "a 2 s turnaround of a 3.2 s horizon kept going"
            # ran dry, or an action played past max_observation_age_s after its capture (T + playback > 5 s)
            assert engine.failure_traceback in SLOW_FAULTS, engine.failure_traceback
            print(f"+2.0 s per chunk: {engine.failure_traceback}")
            assert_motion_revoked(engine)
        finally:
            engine.stop()
        assert dispatched and all(t > (HORIZON_S - TICK_S) / 2 for t, _ in accepts), accepts

        delay.write_text("0")
        time.sleep(3.5)
        engine = engine_for(srv.endpoint, robot_tls(lab), **defaults)
        frozen, armed, infer = {}, {}, engine.client.infer

        # The server is stopped as the first request after tick 20 leaves, whatever the box's speed: waiting for a tick
        # that finds a request in flight may never come when a turnaround (~0.1 s) is shorter than a tick (0.2 s).
        def infer_then_freeze(request, **kwargs):
            if armed and not frozen:
                os.kill(srv.proc.pid, signal.SIGSTOP)
                frozen.update(at=engine.tick_of(request.observation.observation_id), time=time.monotonic(),
                              playback=request.playback_at_submission)
            return infer(request, **kwargs)

        engine.client.infer = infer_then_freeze
        try:
            records, _ = run_episode(engine, frames, on_tick=lambda t: armed.update(tick=t) if t >= 20 else None,
                                     until_failed=True, max_s=60)
            assert frozen, f"no request left after tick 20 in 60 s: {engine.failure_traceback}"
            fault_after = time.monotonic() - frozen["time"]
            print(f"frozen with {frozen['playback']:.1f} s buffered: fault {fault_after:.2f} s later")
            assert engine.failed and "action starvation grace expired" in engine.failure_traceback, \
                engine.failure_traceback
            # played out + grace (+ 1 s for ticks on a loaded box), well before the 5 s request deadline
            assert fault_after <= frozen["playback"] + grace + 1.0 < timeout, (fault_after, frozen)
            assert_motion_revoked(engine)
        finally:
            os.kill(srv.proc.pid, signal.SIGCONT)
            engine.stop()
        assert [t for t, _, _ in records if t >= frozen["at"]] == []  # the frozen request never answered

        time.sleep(3.5)
        log = tmp_path / "rollout.log"
        args = [a for a in remote_rollout_args(srv.endpoint, "temporalflow_remote")
                if not a.startswith(("--inference.refill_seconds", "--inference.action_starvation_grace_s",
                                     "--inference.action_timeout_s", "--inference.max_observation_age_s"))]
        with open(log, "w") as out:
            robot = subprocess.Popen([str(BIN / "lerobot-rollout"), "--strategy.type=base", "--robot.type=sim",
                                      "--robot.env.type=temporalflow_toy", f"--robot.env.fps={FPS}",
                                      "--task=push the square", f"--fps={FPS}", *args, "--duration=60",
                                      f"--inference.tls.ca={lab / 'ca.pem'}",
                                      f"--inference.tls.certificate={lab / 'robot.pem'}",
                                      f"--inference.tls.private_key={lab / 'robot.key'}"],
                                     stdout=out, stderr=subprocess.STDOUT, env=ENV, cwd=tmp_path)
            deadline = time.monotonic() + 240
            while "tick 15 is the first with full history" not in log.read_text(errors="replace"):
                assert robot.poll() is None and time.monotonic() < deadline, log.read_text()[-4000:]
                time.sleep(0.2)
            os.kill(srv.proc.pid, signal.SIGKILL)
            killed = time.monotonic()
            robot.wait(120)
        ended_after, text = time.monotonic() - killed, log.read_text(errors="replace")
        messages = ("Remote inference stopped: Action request deadline exceeded",
                    "Remote inference stopped: Active motion buffer exhausted: action starvation grace expired",
                    "Server presence was lost during control acknowledgement")
        assert any(m in text for m in messages), text[-4000:]
        assert ended_after < HORIZON_S + timeout + 30, ended_after  # + the rollout's own shutdown
        print(f"rollout after kill: rc={robot.returncode}, ended {ended_after:.1f} s later, "
              f"{[m for m in messages if m in text]}")
    finally:
        srv.stop()

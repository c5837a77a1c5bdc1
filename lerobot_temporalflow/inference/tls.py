"""TLS for remote serving: flags in, the Zenoh config LeRobot's transport reads out.

LeRobot's ``ZenohConfig.build`` (lerobot/transport/zenoh.py) loads security settings from a JSON5 file
(``--zenoh.config_file`` on the server, ``--inference.zenoh_config_path`` on the robot) and sets the topology itself.
``TLSConfig`` holds the three files a lab needs (``lerobot-temporalflow-certs`` makes them), checks them before any
socket opens, and writes that file: Zenoh's own ``transport/link/tls`` keys, merged into the user's file when one is
given (a key both set differently is an error naming both).

    server: --tls.certificate=server.pem --tls.private_key=server.key --tls.ca=ca.pem   (mutual TLS by default:
            --tls.mutual=false accepts robots without a certificate, loopback only unless --insecure)
    robot:  --inference.tls.certificate=robot.pem --inference.tls.private_key=robot.key --inference.tls.ca=ca.pem

``check_endpoints`` is the server's exposure rule: a non-loopback endpoint needs mutual TLS, or ``--insecure``.
"""

from __future__ import annotations

import atexit
import datetime as dt
import ipaddress
import json
import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

logger = logging.getLogger(__name__)

TLS_KEY = "transport/link/tls"
Role = Literal["server", "robot"]


# What to do about an out-of-date certificate: lerobot-temporalflow-certs signs more robot certificates with an
# existing CA (--add-robot, a name not yet used: nothing is overwritten), but a server certificate only with a new CA.
RENEW_ADVICE: dict[Role, str] = {
    "robot": "sign a new one with the same CA (lerobot-temporalflow-certs --add-robot <a new name> --out <the CA's "
             "folder>) and give the robot its .pem/.key",
    "server": "a server certificate comes only with a new lab CA (--add-robot signs robot certificates only): "
              "lerobot-temporalflow-certs --out <a new folder> --server-host <each name the robots connect to> "
              "--robot <each robot>, then give the GPU host its server.pem/.key and ca.pem and every robot its own "
              ".pem/.key and the new ca.pem",
}


class TLSSetupError(ValueError):
    """A TLS file or setting that cannot work; the message names the flag and the file."""


def tls_setup_cause(error: BaseException) -> TLSSetupError | None:
    """The TLSSetupError behind `error` (draccus wraps a config __post_init__'s error in its ParsingError), if any."""
    cause = error
    while cause is not None and not isinstance(cause, TLSSetupError):
        cause = cause.__cause__
    return cause


@dataclass
class TLSConfig:
    """Mutual TLS over Zenoh's ``tls/`` links. All paths are PEM files.

    ca:          the lab CA's certificate, the only one this side trusts for the other side's certificate
    certificate: this side's certificate (signed by ``ca``): required on the server, on the robot for mutual TLS
    private_key: its private key
    mutual:      server only: require a robot certificate signed by ``ca`` (mutual TLS; default on)
    """

    ca: str | None = None
    certificate: str | None = None
    private_key: str | None = None
    mutual: bool = True

    @property
    def enabled(self) -> bool:
        return any((self.ca, self.certificate, self.private_key))

    def check(self, role: Role, flag: str) -> None:
        """Every file readable and coherent (key matches certificate, certificate in date and signed by the CA);
        `flag` is the flag prefix the messages name (``--tls`` / ``--inference.tls``)."""
        if not self.enabled:
            return
        if not self.ca:
            raise TLSSetupError(f"{flag}.ca is required with TLS: the lab CA's certificate (ca.pem from "
                                "lerobot-temporalflow-certs) that the other side's certificate is checked against")
        if bool(self.certificate) != bool(self.private_key):
            raise TLSSetupError(f"{flag}.certificate and {flag}.private_key go together (got only "
                                f"{'certificate' if self.certificate else 'private_key'})")
        if role == "server" and not self.certificate:
            raise TLSSetupError(f"{flag}.certificate and {flag}.private_key are required on the server (server.pem "
                                "and server.key from lerobot-temporalflow-certs)")
        ca = _load_certificate(self.ca, f"{flag}.ca")
        if self.certificate:
            cert = _load_certificate(self.certificate, f"{flag}.certificate")
            key = _load_private_key(self.private_key, f"{flag}.private_key")
            if key.public_key().public_numbers() != cert.public_key().public_numbers():
                raise TLSSetupError(f"{flag}.private_key {self.private_key} is not the key of {flag}.certificate "
                                    f"{self.certificate}")
            now = dt.datetime.now(dt.timezone.utc)
            if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
                raise TLSSetupError(f"{flag}.certificate {self.certificate} is valid from {cert.not_valid_before_utc} "
                                    f"to {cert.not_valid_after_utc}, not now ({now:%Y-%m-%d %H:%M} UTC): "
                                    f"{RENEW_ADVICE[role]}")
            try:
                cert.verify_directly_issued_by(ca)
            except Exception as e:  # noqa: BLE001 - ValueError/TypeError/InvalidSignature: all "not this CA's"
                raise TLSSetupError(f"{flag}.certificate {self.certificate} is not signed by {flag}.ca {self.ca} "
                                    f"({type(e).__name__}): the other side would refuse it") from e

    def zenoh_settings(self, role: Role) -> dict[str, object]:
        """Zenoh's ``transport/link/tls/*`` keys for this side (absolute paths; zenoh reads them at open)."""
        if not self.enabled:
            return {}
        a = {k: str(Path(v).resolve()) for k, v in
             (("ca", self.ca), ("certificate", self.certificate), ("private_key", self.private_key)) if v}
        if role == "server":
            out = {"listen_certificate": a["certificate"], "listen_private_key": a["private_key"],
                   "enable_mtls": self.mutual}
            if self.mutual:
                out["root_ca_certificate"] = a["ca"]
            return out
        out = {"root_ca_certificate": a["ca"], "verify_name_on_connect": True,
               "enable_mtls": "certificate" in a}
        if "certificate" in a:
            out.update(connect_certificate=a["certificate"], connect_private_key=a["private_key"])
        return out


def _load_certificate(path: str, flag: str):
    from cryptography import x509

    data = _read(path, flag)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError as e:
        raise TLSSetupError(f"{flag} {path}: not a PEM certificate ({e})") from e


def _load_private_key(path: str, flag: str):
    from cryptography.hazmat.primitives import serialization

    data = _read(path, flag)
    try:
        return serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as e:
        raise TLSSetupError(f"{flag} {path}: not an unencrypted PEM private key ({e})") from e


def _read(path: str, flag: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise TLSSetupError(f"{flag} {path}: cannot read it ({e.strerror or e})") from e


# The Zenoh config file LeRobot's transport reads ---------------------------------------------------------------
def write_zenoh_config(settings: dict[str, object], base_file: str | None, base_flag: str) -> str:
    """A JSON5 file: `base_file` (the user's Zenoh config, ACLs and all) with `settings` under transport/link/tls.
    A key the base sets to another value is an error naming both. The file holds paths only, no key material; it
    lives in a private temporary folder removed at exit."""
    import zenoh

    config = zenoh.Config.from_file(base_file) if base_file else zenoh.Config()
    for key, value in settings.items():
        present = json.loads(config.get_json(f"{TLS_KEY}/{key}"))
        if base_file and present is not None and present != value:
            raise TLSSetupError(f"{base_flag} {base_file} sets {TLS_KEY}/{key}={present!r}, the TLS flags "
                                f"{value!r}: give TLS in one place")
        config.insert_json5(f"{TLS_KEY}/{key}", json.dumps(value))
    folder = Path(tempfile.mkdtemp(prefix="temporalflow-zenoh-"))
    atexit.register(shutil.rmtree, folder, True)
    path = folder / "zenoh.json5"
    path.write_text(str(config))  # str(zenoh.Config) is the whole config as JSON, which JSON5 reads
    return str(path)


def file_tls(config_file: str | None) -> dict[str, object]:
    """The transport/link/tls keys a user's Zenoh config file sets (non-null), {} without a file."""
    if not config_file:
        return {}
    import zenoh

    tls = json.loads(zenoh.Config.from_file(config_file).get_json(TLS_KEY)) or {}
    return {k: v for k, v in tls.items() if v is not None}


# The server's exposure rule ------------------------------------------------------------------------------------
def endpoint_host(endpoint: str) -> tuple[str, str]:
    """('tcp', '127.0.0.1') from 'tcp/127.0.0.1:7447' (also [::1]:port and #-suffixed Zenoh options)."""
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        raise ValueError(f"Zenoh endpoint {endpoint!r}: expected <protocol>/<host>:<port>, e.g. tls/gpu-host:7447")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    host = address[1:address.index("]")] if address.startswith("[") else address.rsplit(":", 1)[0]
    return proto, host


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_endpoints(listen: list[str], connect: list[str], tls: dict[str, object], insecure: bool) -> None:
    """Refuse what would expose the one session: a non-loopback listen endpoint without mutual TLS (unless
    `insecure`), a tls/ endpoint without a certificate, a plain endpoint next to TLS settings (an unencrypted door
    beside them), a plain connect endpoint (a router) off this machine. `tls`: the merged transport/link/tls keys."""
    has_tls = bool(tls.get("listen_certificate"))
    mutual = has_tls and bool(tls.get("enable_mtls")) and bool(tls.get("root_ca_certificate"))
    for endpoint in listen:
        proto, host = endpoint_host(endpoint)
        if proto == "tls" and not has_tls:
            raise TLSSetupError(f"endpoint {endpoint} is TLS but no certificate is set: pass --tls.certificate, "
                                "--tls.private_key and --tls.ca (lerobot-temporalflow-certs makes them)")
        if proto != "tls" and has_tls:
            raise TLSSetupError(f"endpoint {endpoint} is plain {proto} while TLS is configured: every endpoint must "
                                f"be tls/ (e.g. tls/{host}:7447), or the session is reachable unencrypted beside it")
        if is_loopback(host) or insecure:
            continue
        if proto != "tls":
            raise TLSSetupError(
                f"refusing {endpoint} without TLS: it is reachable from the network, traffic would be unencrypted "
                "and whoever reaches the port can take the one session. Make certificates (lerobot-temporalflow-certs "
                "--out certs --server-host <this host's name or address> --robot <robot>), then serve on "
                f"tls/{host}:<port> with --tls.certificate=certs/server.pem --tls.private_key=certs/server.key "
                "--tls.ca=certs/ca.pem; or keep tcp/127.0.0.1 and an SSH tunnel; or pass --insecure on a network "
                "you trust")
        if not mutual:
            raise TLSSetupError(
                f"refusing {endpoint} with TLS but without client certificates (--tls.mutual=false): whoever reaches "
                "the port can take the one session. Keep --tls.mutual=true (robots present <robot>.pem), or pass "
                "--insecure on a network you trust")
    for endpoint in connect:  # a router (--zenoh.mode=client): its TLS and ACLs come from --zenoh.config_file
        proto, host = endpoint_host(endpoint)
        if proto != "tls" and not is_loopback(host) and not insecure:
            raise TLSSetupError(f"refusing to connect to {endpoint} without TLS: the session would cross the network "
                                "unencrypted. Connect to the router on tls/ with its TLS settings in "
                                "--zenoh.config_file, or pass --insecure on a network you trust")

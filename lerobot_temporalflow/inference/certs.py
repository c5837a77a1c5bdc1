"""``lerobot-temporalflow-certs``: a lab CA plus the server's and the robots' certificates for mutual TLS.

    lerobot-temporalflow-certs --out certs --server-host gpu-host.lab --server-host 10.0.0.5 --robot so101-a

writes, into a new folder ``certs/``::

    ca.pem        the lab CA's certificate: copy it to the server and to every robot (both sides trust only it)
    ca.key        the CA's private key: keep it on this machine, it signs every certificate (``--add-robot``)
    server.pem    the server's certificate (its names: every --server-host, the ones the robots connect to)
    server.key    its private key: the GPU host only
    <robot>.pem   one client certificate per --robot (the server requires one signed by the CA: mutual TLS)
    <robot>.key   its private key: that robot only

Keys are ECDSA P-256 (what rustls, Zenoh's TLS, accepts), PKCS#8 PEM, mode 0600. Everything is made with the
``cryptography`` library: nothing here is hand-rolled crypto. The folder is written whole or not at all (a temporary
folder renamed into place); an existing file is never overwritten. ``--add-robot NAME --out certs`` signs one more
robot certificate with the existing CA.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

CA_NAME = "lerobot-temporalflow lab CA"
DEFAULT_DAYS = 365


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as e:  # a declared dependency; only a broken install lacks it
        raise ImportError("lerobot-temporalflow-certs needs the 'cryptography' package: pip install "
                          "cryptography") from e
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


@dataclass(frozen=True)
class Issued:
    """A private key and its certificate (cryptography objects)."""

    key: object
    certificate: object

    def key_pem(self) -> bytes:
        _, _, serialization, _, _, _ = _crypto()
        return self.key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption())

    def certificate_pem(self) -> bytes:
        _, _, serialization, _, _, _ = _crypto()
        return self.certificate.public_bytes(serialization.Encoding.PEM)


def _san(host: str):
    x509 = _crypto()[0]
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _validity(days: float, not_before: dt.datetime | None, not_after: dt.datetime | None):
    start = not_before or dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)  # clocks a little apart
    return start, not_after or start + dt.timedelta(days=days)


def make_ca(common_name: str = CA_NAME, days: float = 10 * DEFAULT_DAYS) -> Issued:
    """A self-signed CA that may sign end-entity certificates only (path length 0)."""
    x509, hashes, _, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    start, end = _validity(days, None, None)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return Issued(key, cert)


def issue(ca: Issued, common_name: str, *, hosts: list[str] = (), server: bool, days: float = DEFAULT_DAYS,
          not_before: dt.datetime | None = None, not_after: dt.datetime | None = None) -> Issued:
    """An end-entity certificate signed by `ca`: a server one (serverAuth, its names `hosts` as DNS/IP SANs, what
    the robot checks the endpoint against) or a client one (clientAuth). not_before/not_after: for tests (expired)."""
    x509, hashes, _, ec, EKU, NameOID = _crypto()
    if server and not hosts:
        raise ValueError("a server certificate needs at least one host name or address (--server-host)")
    key = ec.generate_private_key(ec.SECP256R1())
    start, end = _validity(days, not_before, not_after)
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
               .issuer_name(ca.certificate.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                            content_commitment=False, key_encipherment=False, data_encipherment=False,
                                            key_agreement=False, encipher_only=False, decipher_only=False),
                              critical=True)
               .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH if server else EKU.CLIENT_AUTH]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False))
    names = list(hosts) if server else [common_name]
    builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in names]), critical=False)
    return Issued(key, builder.sign(ca.key, hashes.SHA256()))


def write_pair(folder: Path, stem: str, issued: Issued) -> tuple[Path, Path]:
    """<stem>.pem and <stem>.key (0600) in `folder`; refuses to overwrite either."""
    cert, key = folder / f"{stem}.pem", folder / f"{stem}.key"
    for path in (cert, key):
        if path.exists():
            raise FileExistsError(f"{path} exists: certificates are never overwritten (choose another --out or name)")
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(issued.key_pem())
    cert.write_bytes(issued.certificate_pem())
    return cert, key


def load_ca(folder: Path) -> Issued:
    x509, _, serialization, _, _, _ = _crypto()
    cert, key = folder / "ca.pem", folder / "ca.key"
    for path in (cert, key):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: --add-robot signs with the CA that --out {folder} was made "
                                    "with")
    return Issued(serialization.load_pem_private_key(key.read_bytes(), password=None),
                  x509.load_pem_x509_certificate(cert.read_bytes()))


_SAFE = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


def _check_name(name: str, what: str) -> str:
    if not name or not set(name) <= _SAFE or name.startswith(".") or name in ("ca", "server"):
        raise ValueError(f"{what} {name!r}: use letters, digits, '-', '_' and '.' (not 'ca' or 'server'); it names "
                         "the certificate's files")
    return name


def make_lab(out: Path, server_hosts: list[str], robots: list[str], days: float = DEFAULT_DAYS) -> dict[str, Path]:
    """The whole folder of the module docstring, written whole or not at all. Returns name -> path."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty: certificates are never overwritten (to sign one more "
                              f"robot with its CA: --add-robot NAME --out {out})")
    robots = [_check_name(r, "--robot") for r in robots]
    if len(set(robots)) != len(robots):
        raise ValueError(f"--robot names repeat: {robots}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        ca = make_ca(days=max(days, 10 * DEFAULT_DAYS))
        paths = {}
        paths["ca.pem"], paths["ca.key"] = write_pair(tmp, "ca", ca)
        paths["server.pem"], paths["server.key"] = write_pair(
            tmp, "server", issue(ca, server_hosts[0], hosts=server_hosts, server=True, days=days))
        for robot in robots:
            paths[f"{robot}.pem"], paths[f"{robot}.key"] = write_pair(tmp, robot, issue(ca, robot, server=False,
                                                                                        days=days))
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.chmod(out, 0o700)
    return {name: out / path.name for name, path in paths.items()}


def add_robot(out: Path, robot: str, days: float = DEFAULT_DAYS) -> tuple[Path, Path]:
    ca = load_ca(Path(out))
    return write_pair(Path(out), _check_name(robot, "--add-robot"), issue(ca, robot, server=False, days=days))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lerobot-temporalflow-certs", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--out", type=Path, required=True, help="a new (or empty) folder")
    p.add_argument("--server-host", action="append", default=[],
                   help="a name or address the robots connect to (repeat); the robot's --inference.endpoint host "
                        "must be one of them")
    p.add_argument("--robot", action="append", default=[], help="a robot client certificate name (repeat; default: "
                                                                "robot)")
    p.add_argument("--add-robot", metavar="NAME", help="sign one more robot certificate with the CA in --out")
    p.add_argument("--days", type=float, default=DEFAULT_DAYS, help=f"validity of the server and robot "
                                                                     f"certificates (default {DEFAULT_DAYS})")
    a = p.parse_args(argv)
    try:
        if a.add_robot:
            if a.server_host or a.robot:
                p.error("--add-robot signs one robot certificate: no --server-host / --robot with it")
            cert, key = add_robot(a.out, a.add_robot, a.days)
            print(f"{cert}\n{key}")
            return 0
        if not a.server_host:
            p.error("--server-host is required: the name or address the robots connect to (e.g. gpu-host.lab, "
                    "10.0.0.5; for a loopback test 127.0.0.1)")
        paths = make_lab(a.out, a.server_host, a.robot or ["robot"], a.days)
    except (OSError, ValueError) as e:
        print(f"lerobot-temporalflow-certs: error: {e}", file=sys.stderr)
        return 2
    robots = [n.removesuffix(".pem") for n in paths if n.endswith(".pem") and n not in ("ca.pem", "server.pem")]
    print(f"wrote {a.out}: ca.pem ca.key server.pem server.key " + " ".join(f"{r}.pem {r}.key" for r in robots))
    print("  GPU host: server.pem server.key ca.pem  |  each robot: <robot>.pem <robot>.key ca.pem  |  keep ca.key "
          "here")
    return 0


if __name__ == "__main__":
    sys.exit(main())

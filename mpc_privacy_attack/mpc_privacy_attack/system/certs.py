"""``mpc-privacy certs``: a private certificate authority and one certificate per host (issue 14).

The cloud link (the cloud domain between the plant host and the cloud host) runs over Fast DDS's
TCP transport with TLS and mutual verification (:mod:`mpc_privacy_cloud.ros.transport`). Its
credentials are made here, with the ``cryptography`` library and nothing else:

* ``ca.pem``: the project's own certificate authority (self-signed, ``CA:TRUE, pathlen:0``). Each
  host trusts this certificate and nothing else (``verify_file`` of the TLS profile).
* ``<host>.pem`` and ``<host>-key.pem``: the host's certificate (signed by the CA; subject
  ``CN=<host>``; subjectAltName the host name and, when given, its IP address; extended key usage
  server *and* client authentication, since either end of a TCP connection may be the TLS server)
  followed by the CA certificate (the chain Fast DDS presents), and its private key (PKCS#8, no
  password, file mode 0600).
* The CA's private key is discarded unless ``--keep-ca-key`` (then ``ca-key.pem``, mode 0600):
  without it, no further certificate can be signed by this CA, so the set of hosts that can ever
  join is exactly the set made here.

Keys are ECDSA on P-256 (TLS 1.2/1.3 with ECDHE: no Diffie-Hellman parameter file is needed).
These files are the link's credentials, not the privacy key of the paper (R, r, P, ... never
leave the proxy); a host's key file must still stay on that host.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import ipaddress
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from mpc_privacy_cloud.ros.transport import (
    CLOUD_HOST_ROLES,
    ProfileError,
    TlsFiles,
    check_profile,
    cloud_host_profile,
    relay_profile,
    write_profile,
)

#: A host name as the certificate's CN and DNS subjectAltName (also a file name).
_HOST_RE = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?$")
CA_FILE = "ca.pem"
CA_KEY_FILE = "ca-key.pem"


@dataclass(frozen=True)
class HostSpec:
    """One host of the link: its name and, optionally, the IP address it is reached at."""

    name: str
    address: str | None = None


@dataclass(frozen=True)
class HostCredentials:
    """The files of one host: certificate chain, private key, and the CA certificate to trust."""

    name: str
    cert_chain_file: Path
    private_key_file: Path
    ca_file: Path


def parse_hosts(text: str) -> list[HostSpec]:
    """Parse ``--hosts``: comma-separated ``NAME`` or ``NAME=IPV4``, e.g. ``plant=10.0.0.1,cloud``.

    Raises
    ------
    ValueError
        On an empty list, a repeated or malformed name, or an address that is not an IP address.
    """
    hosts: list[HostSpec] = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        name, _, address = item.partition("=")
        if not _HOST_RE.match(name):
            raise ValueError(f"host name {name!r}: letters, digits and '-' only (1-63 characters)")
        if address:
            ipaddress.ip_address(address)  # ValueError if malformed
        hosts.append(HostSpec(name, address or None))
    if not hosts:
        raise ValueError("--hosts names no host")
    names = [h.name for h in hosts]
    if len(set(names)) != len(names) or CA_FILE.removesuffix(".pem") in names:
        raise ValueError(f"host names must be distinct and not 'ca': {names}")
    return hosts


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600 from the start (never readable by others)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def make_certificates(out: Path, hosts: Sequence[HostSpec], *, days: int = 825,
                      keep_ca_key: bool = False) -> dict[str, HostCredentials]:
    """Make a private CA and one CA-signed certificate and key per host in ``out``.

    Parameters
    ----------
    out
        Directory (created if missing). Existing files of the same names are replaced.
    hosts
        The hosts; each gets ``<name>.pem`` (its certificate, then the CA's) and ``<name>-key.pem``.
    days
        Validity of every certificate from now (the CA's too).
    keep_ca_key
        Also write the CA's private key (``ca-key.pem``); by default it is discarded.

    Returns
    -------
    dict
        Host name to its :class:`HostCredentials`.
    """
    if days < 1:
        raise ValueError("days must be positive")
    out.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.UTC) - _dt.timedelta(minutes=5)  # tolerate a little clock skew
    until = now + _dt.timedelta(days=days)
    pem = serialization.Encoding.PEM
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "mpc-privacy"),
                         x509.NameAttribute(NameOID.COMMON_NAME, "mpc-privacy cloud link CA")])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now).not_valid_after(until)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                            key_encipherment=False, data_encipherment=False, key_agreement=False,
                                            key_cert_sign=True, crl_sign=True, encipher_only=False,
                                            decipher_only=False), critical=True)
               .add_extension(ca_ski, critical=False)
               .sign(ca_key, hashes.SHA256()))
    ca_pem = ca_cert.public_bytes(pem)
    (out / CA_FILE).write_bytes(ca_pem)
    if keep_ca_key:
        _write_private(out / CA_KEY_FILE, ca_key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    else:
        (out / CA_KEY_FILE).unlink(missing_ok=True)
    made: dict[str, HostCredentials] = {}
    for host in hosts:
        key = ec.generate_private_key(ec.SECP256R1())
        names: list[x509.GeneralName] = [x509.DNSName(host.name)]
        if host.address:
            names.append(x509.IPAddress(ipaddress.ip_address(host.address)))
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "mpc-privacy"),
                                         x509.NameAttribute(NameOID.COMMON_NAME, host.name)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                             key_encipherment=False, data_encipherment=False, key_agreement=True,
                                             key_cert_sign=False, crl_sign=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(names), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        chain = out / f"{host.name}.pem"
        chain.write_bytes(cert.public_bytes(pem) + ca_pem)
        key_file = out / f"{host.name}-key.pem"
        _write_private(key_file, key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
        made[host.name] = HostCredentials(host.name, chain, key_file, out / CA_FILE)
    return made


def host_credentials(directory: Path, host: str) -> HostCredentials:
    """The credential files of ``host`` in a directory made by :func:`make_certificates`.

    Raises
    ------
    FileNotFoundError
        If the CA certificate, the host's certificate or its key is missing.
    """
    creds = HostCredentials(host, directory / f"{host}.pem", directory / f"{host}-key.pem", directory / CA_FILE)
    for path in (creds.cert_chain_file, creds.private_key_file, creds.ca_file):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing (make it with `mpc-privacy certs --out {directory} ...`)")
    return creds


def add_certs_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``mpc-privacy certs`` on the CLI's subparsers (``set_defaults(func=...)``)."""
    c = sub.add_parser("certs", help="make a private CA and one TLS certificate per host (the cloud link)")
    c.add_argument("--out", required=True, help="directory for ca.pem, <host>.pem and <host>-key.pem")
    c.add_argument("--hosts", default="plant,cloud",
                   help="comma-separated NAME or NAME=IP (default: plant,cloud)")
    c.add_argument("--days", type=int, default=825, help="validity in days (default: 825)")
    c.add_argument("--keep-ca-key", action="store_true",
                   help="also write the CA's private key (ca-key.pem); by default it is discarded")
    c.set_defaults(func=run_certs)


def run_certs(args: argparse.Namespace) -> int:
    """``mpc-privacy certs``: make the credentials and print what was written."""
    try:
        hosts = parse_hosts(args.hosts)
    except ValueError as exc:
        print(f"mpc-privacy certs: {exc}", file=sys.stderr)
        return 2
    made = make_certificates(Path(args.out), hosts, days=args.days, keep_ca_key=args.keep_ca_key)
    out = Path(args.out)
    print(f"certs: CA {out / CA_FILE}" + (f" (its key: {out / CA_KEY_FILE})" if args.keep_ca_key
                                          else " (its key discarded)"))
    for creds in made.values():
        print(f"certs: {creds.name}: {creds.cert_chain_file}, {creds.private_key_file} (copy to that host only)")
    return 0


def add_link_profile_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``mpc-privacy link-profile`` (writes one host process's Fast DDS profile of the link)."""
    c = sub.add_parser("link-profile", help="write the Fast DDS TCP+TLS profile of one process on the cloud link")
    c.add_argument("--role", required=True, choices=("relay", *CLOUD_HOST_ROLES),
                   help="relay (plant host) or a cloud-host process")
    c.add_argument("--certs", required=True, help="directory with ca.pem, <host>.pem, <host>-key.pem (this host's)")
    c.add_argument("--host", required=True, help="this host's name in the certificates (e.g. plant, cloud)")
    c.add_argument("--cloud-address", required=True, help="IPv4 address of the cloud host on the link")
    c.add_argument("--out", required=True, help="the XML file to write")
    c.set_defaults(func=run_link_profile)


def run_link_profile(args: argparse.Namespace) -> int:
    """``mpc-privacy link-profile``: write and check the profile; print how to use it."""
    try:
        creds = host_credentials(Path(args.certs).resolve(), args.host)
        tls = TlsFiles(creds.cert_chain_file, creds.private_key_file, creds.ca_file)
        profile = (relay_profile(tls, args.cloud_address) if args.role == "relay"
                   else cloud_host_profile(args.role, args.cloud_address, tls))
        path = write_profile(Path(args.out), profile)
        check_profile(path)
    except (FileNotFoundError, ValueError, ProfileError) as exc:
        print(f"mpc-privacy link-profile: {exc}", file=sys.stderr)
        return 2
    print(f"link-profile: {path} ({args.role}); run that process with FASTRTPS_DEFAULT_PROFILES_FILE={path} "
          "ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT and no ROS_STATIC_PEERS")
    return 0

"""Throwaway X.509 certificates for TLS tests: a CA, a server certificate, client certificates.

    pki = make_pki(tmp_path, clients=("uavsched-demo", "dispatch-demo"))
    pki.ca_file, pki.server.cert_file, pki.server.key_file   # for the broker
    pki.clients["dispatch-demo"].cert_file                   # CN = the MQTT user it stands for

Keys are EC P-256, certificates valid for a day from an hour ago, the server one for
127.0.0.1 and localhost. Key files are written 0600. Nothing here is fit for production:
the CA key sits next to its certificate.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

SERVER_NAMES = ("localhost",)
SERVER_IPS = ("127.0.0.1",)


@dataclass(frozen=True)
class CertFiles:
    """A PEM certificate and its PEM private key."""

    cert_file: Path
    key_file: Path


@dataclass(frozen=True)
class Pki:
    """A CA, a server certificate it signed, and client certificates by common name."""

    ca_file: Path
    ca: CertFiles
    server: CertFiles
    clients: dict[str, CertFiles]


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "uavsched tests"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _write(directory: Path, stem: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> CertFiles:
    cert_file = directory / f"{stem}.crt"
    key_file = directory / f"{stem}.key"
    cert_file.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(key_pem)
    return CertFiles(cert_file, key_file)


def _issue(
    subject: str,
    issuer: x509.Name,
    signing_key: ec.EllipticCurvePrivateKey,
    *,
    ca: bool = False,
    server: bool = False,
    key: ec.EllipticCurvePrivateKey | None = None,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    own_key = key or ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(subject))
        .issuer_name(issuer)
        .public_key(own_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if ca:
        builder = builder.add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
    else:
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    if server:
        alt_names: list[x509.GeneralName] = [x509.DNSName(n) for n in SERVER_NAMES]
        alt_names += [x509.IPAddress(ipaddress.ip_address(ip)) for ip in SERVER_IPS]
        builder = builder.add_extension(x509.SubjectAlternativeName(alt_names), critical=False)
    return builder.sign(signing_key, hashes.SHA256()), own_key


def make_pki(directory: Path, clients: tuple[str, ...] = (), *, ca_name: str = "uavsched test CA") -> Pki:
    """A fresh CA in `directory` (created if missing), a server certificate for 127.0.0.1 and
    localhost, and one client certificate per name in `clients` (its common name)."""
    directory.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert, _ = _issue(ca_name, _name(ca_name), ca_key, ca=True, key=ca_key)
    ca = _write(directory, "ca", ca_cert, ca_key)
    server_cert, server_key = _issue("localhost", ca_cert.subject, ca_key, server=True)
    server = _write(directory, "server", server_cert, server_key)
    issued: dict[str, CertFiles] = {}
    for i, common_name in enumerate(clients):
        cert, key = _issue(common_name, ca_cert.subject, ca_key)
        issued[common_name] = _write(directory, f"client{i}", cert, key)
    return Pki(ca_file=ca.cert_file, ca=ca, server=server, clients=issued)

"""Throwaway certificates for the Zenoh TLS tests, made with the openssl CLI by the same
commands docs/security.md gives the operator ("Zenoh over TLS": making the certificates)."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

CA_EXT = ("-addext", "basicConstraints=critical,CA:TRUE",
          "-addext", "keyUsage=critical,keyCertSign,cRLSign")
EC = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
SERVER_EXT = ("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
              "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n")
CLIENT_EXT = "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth\n"


def have_openssl() -> bool:
    return shutil.which("openssl") is not None


def _run(cwd: Path, *args: str) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {' '.join(args)} failed: {r.stderr.strip()}")


@dataclass(frozen=True, slots=True)
class Pki:
    """One CA and the certificates it signed, in ``folder``: ``<name>.pem`` / ``<name>.key``."""

    folder: Path

    @property
    def ca(self) -> str:
        return str(self.folder / "ca.pem")

    def cert(self, name: str) -> str:
        return str(self.folder / f"{name}.pem")

    def key(self, name: str) -> str:
        return str(self.folder / f"{name}.key")


def make_ca(folder: Path, cn: str = "convoy-relay CA") -> Pki:
    folder.mkdir(parents=True, exist_ok=True)
    _run(folder, "req", "-x509", *EC, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
         "-subj", f"/CN={cn}", *CA_EXT)
    return Pki(folder)


def issue(pki: Pki, name: str, *, server: bool = False, ext: str | None = None) -> None:
    """A certificate with CN ``name`` signed by ``pki``'s CA (a server one: SAN 127.0.0.1)."""
    f = pki.folder
    (f / f"{name}.ext").write_text(ext or (SERVER_EXT if server else CLIENT_EXT))
    _run(f, "req", *EC, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
    _run(f, "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
         "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    (f / f"{name}.key").chmod(0o600)

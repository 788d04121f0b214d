"""Flower's deployment engine on the workload: ``python deploy.py WORKLOAD_DIR PLAIN_PY RESULT_JSON``.

Runs in Flower's own virtualenv (docs/performance.md), never with cvfl. It starts, on loopback, one
``flower-superlink`` and one ``flower-supernode`` per client (``--node-config partition-id=K``), then
``flwr run`` of this directory (a Flower app project: ``peers_flower.py``), and waits for the ServerApp
to write RESULT. TLS: the SuperLink serves a certificate of a CA made here for this run (SAN 127.0.0.1),
which every SuperNode and ``flwr run`` verify (``--root-certificates``). Flower 1.42's TLS authenticates
the SuperLink only; its SuperNodes are not authenticated by certificates (Flower has key-based SuperNode
authentication instead, not used here), so this is TLS, not cvfl's mutual TLS; the SuperLink's own
helper process (flower-superexec) talks to it over Flower's local runtime API in plaintext, as Flower
starts it. Every process it starts is ended when it returns, fails or is interrupted.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

HERE = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _certificates(directory: Path) -> tuple[Path, Path, Path]:
    """Write a CA and the SuperLink's certificate and key for 127.0.0.1; return (ca, cert, key) paths."""
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "cvfl bench peers CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    san = x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")])
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(san, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    paths = directory / "ca.pem", directory / "superlink.pem", directory / "superlink.key"
    paths[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths[1].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths[2].write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return paths


def main(workload: Path, plain: Path, result: Path) -> None:
    """Run the workload on a SuperLink and one SuperNode per client; end them all."""
    clients = int(json.loads((workload / "workload.json").read_text())["clients"])
    timeout_s = float(os.environ.get("CVFL_PEERS_TIMEOUT", "3600"))
    children: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="cvfl-peers-flower-") as tmp:
        home = Path(tmp)
        env = dict(os.environ, FLWR_HOME=str(home / "flwr"))
        ca, cert, key = _certificates(home)
        port = _free_port()
        bin_dir = Path(sys.executable).parent
        logs = result.parent

        def start(argv: list[str], log: str) -> subprocess.Popen:
            with open(logs / log, "wb") as sink:
                child = subprocess.Popen(argv, stdout=sink, stderr=subprocess.STDOUT, env=env, cwd=home)
            children.append(child)
            return child

        try:
            start(
                [str(bin_dir / "flower-superlink"), "--ssl-ca-certfile", str(ca), "--ssl-certfile", str(cert),
                 "--ssl-keyfile", str(key), "--host", "127.0.0.1", "--port", str(port),
                 "--disable-runtime-dependency-installation"],
                "flower-deployment-superlink.log",
            )  # fmt: skip
            for k in range(clients):
                start(
                    [str(bin_dir / "flower-supernode"), "--superlink", f"127.0.0.1:{port}", "--root-certificates",
                     str(ca), "--node-config", f"partition-id={k} num-partitions={clients}",
                     "--port", str(_free_port())],
                    f"flower-deployment-supernode-{k}.log",
                )  # fmt: skip
            (home / "flwr").mkdir()
            (home / "flwr" / "config.toml").write_text(
                f'[superlink]\ndefault = "peers"\n\n[superlink.peers]\naddress = "127.0.0.1:{port}"\n'
                f'root-certificates = "{ca}"\n'
            )
            overrides = f'workload="{workload}" plain="{plain}" result="{result}"'
            deadline = time.monotonic() + timeout_s
            while True:  # the SuperLink takes a while to listen: flwr run until it is accepted
                done = subprocess.run(
                    [str(bin_dir / "flwr"), "run", str(HERE), "peers", "--run-config", overrides],
                    env=env, cwd=home, capture_output=True, text=True,
                )  # fmt: skip
                if done.returncode == 0:
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"flwr run failed: {done.stdout}{done.stderr}")
                time.sleep(0.5)
            while not result.is_file():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no result after {timeout_s:.0f} s")
                if children[0].poll() is not None:
                    raise RuntimeError(f"flower-superlink ended with exit code {children[0].returncode}")
                time.sleep(0.1)
        finally:
            for child in children:
                if child.poll() is None:
                    child.send_signal(signal.SIGTERM)
            for child in children:
                try:
                    child.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    child.kill()


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: python deploy.py WORKLOAD_DIR PLAIN_PY RESULT_JSON")
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))  # run the finally: end every child
    main(Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve(), Path(sys.argv[3]).resolve())

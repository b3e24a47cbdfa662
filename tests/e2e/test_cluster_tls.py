"""`swarm sweep --cluster tls://...`: a scheduler and a worker on 127.0.0.1 that speak only TLS
(a throwaway CA, tests/e2e/conftest.py), the client's certificates from Dask's configuration
in its environment, as docs/cluster.md says. Without them, or over tcp://, the sweep does not
start: one line, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from deadlines import deadline

pytest.importorskip("distributed")

from conftest import make_certs  # noqa: E402
from dask_loopback import ENV, DaskCluster  # noqa: E402

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SWEEP = f"""base = "{(ROOT / 'configs' / 'paper.toml').as_posix()}"
duration = 0.05
repeats = 2
"""


def sweep(*args, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", "sweep", *map(str, args),
                           "--no-report"], capture_output=True, text=True, cwd=ROOT, env=env,
                          timeout=deadline(120))


def test_a_sweep_over_dask_tls(tmp_path):
    certs = make_certs(tmp_path / "certs")
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(SWEEP + '[grid]\n"links.sense.latency" = [0.0, 0.01]\n')
    tls_env = {**ENV, "DASK_DISTRIBUTED__COMM__TLS__CA_FILE": str(certs["ca"]),
               "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT": str(certs["cert"]),
               "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY": str(certs["key"])}
    c = DaskCluster(tmp_path / "cluster", tls=certs)
    try:
        c.start(workers=1)
        p = sweep(sweep_file, "--out", tmp_path / "out", "--cluster", c.address, env=tls_env)
        assert p.returncode == 0, p.stderr
        assert "4 runs done now, 0 already done" in p.stdout
        for env, address in ((ENV, c.address), (tls_env, c.address.replace("tls", "tcp"))):
            p = sweep(sweep_file, "--out", tmp_path / "refused", "--cluster", address, env=env)
            assert "Traceback" not in p.stderr, p.stderr
            assert p.returncode == 2, (p.returncode, p.stderr)
            lines = [line for line in p.stderr.splitlines() if line.strip()]
            assert len(lines) == 1, p.stderr
            assert lines[0].startswith(f"error: --cluster {address}: cannot reach"), lines[0]
            assert not (tmp_path / "refused").exists()
    finally:
        c.stop()

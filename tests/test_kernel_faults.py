"""The fault layer checked against the kernel (issue 13, part 1): one TCP point and one
UDP point of bench/kernel_faults.py, real packet loss by nftables on the wire between
network namespaces (root, iproute2 and nftables; skipped otherwise, with the reason).
What bench/KERNEL_FAULTS.md reports must hold: over TCP 5 % loss on a link loses no
message and turns into delay (a retransmission holds the messages behind it for more
than a message period); over UDP the same loss loses messages and adds no delay."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, child_env

N = 200  # messages at 50 Hz per condition


def _unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (network namespaces, nftables)"
    for tool, pkg in (("ip", "iproute2"), ("nft", "nftables")):
        if shutil.which(tool) is None:
            return f"needs {pkg} ('{tool}' not found; .ci/run installs it)"
    return None


@pytest.mark.solo  # it measures delays: alone, after the parallel suite (a loaded host gave UDP a 25 ms p99)
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_kernel_loss_tcp_delays_and_udp_loses(tmp_path: Path) -> None:
    why = _unavailable()
    if why:
        pytest.skip(why)
    out = tmp_path / "kf.json"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "kernel_faults.py"), "--part", "bare",
                        "--only", "^(tcp|udp)-5$", "--n", str(N), "--out", str(out)],
                       env=child_env(), capture_output=True, text=True, timeout=220)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = {x["spec"]["name"]: x for x in json.loads(out.read_text())["parts"]["bare"]["results"]}
    tcp, udp = res["tcp-5"]["stats"], res["udp-5"]["stats"]
    assert tcp["sent"] == N and tcp["delivered"] == N, tcp  # TCP: no message lost ...
    assert tcp["age_ms"]["max"] > 20.0, tcp["age_ms"]  # ... but held back by retransmission
    assert udp["sent"] == N and 0.8 * N <= udp["delivered"] < N, udp  # UDP: lost ...
    assert udp["age_ms"]["p99"] < 20.0, udp["age_ms"]  # ... and not delayed
    assert not [ln for ln in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True
                                            ).stdout.splitlines() if ln.startswith("kf")]  # nothing left


def test_a_plain_udp_endpoint_gets_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    """What the kernel measurement found (a local send error ends a zenoh UDP session):
    the runtime says so for a plain udp/ endpoint, not for tcp/ or reliable UDP."""
    from swarm.wire.transport import endpoints

    with caplog.at_level("WARNING"):
        assert endpoints(["tcp/127.0.0.1:7447", "udp/10.0.0.1:7447?rel=1"]) == [
            "tcp/127.0.0.1:7447", "udp/10.0.0.1:7447?rel=1"]
        assert not caplog.records
        endpoints(["udp/10.0.0.1:7447"])
    assert len(caplog.records) == 1 and "udp/10.0.0.1:7447?rel=1" in caplog.records[0].getMessage()

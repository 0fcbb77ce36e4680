"""Benchmark: what one agent process costs in resident memory (issue 17, lean agents).

Two parts, per configuration (Kalman agent with fusion on, Kalman agent with fusion off, LSTM
agent):
1. import RSS: a fresh interpreter imports the agent's modules group by group, in the order the
   agent does, then loads the compiled kernels the configuration uses (from numba's cache: run
   once before, so that nothing compiles), and prints the peak RSS (VmHWM) after each group and
   what it added;
2. run RSS: a short lockstep run of the built-in scene (its first `--seconds`) with real processes,
   and each agent's peak RSS as its metrics.json reports it (`rss_mb`).
Usage: python tests/benchmarks/bench_agent_memory.py [--seconds 3] [--skip-run]
(runs `python -m launcher` from the working directory: run it from another checkout to measure that one)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

# the agent's imports in its own order; the learned predictor's only for the LSTM configuration
GROUPS: dict[str, list[str]] = {
    "numpy": ["numpy"],
    "zenoh + cryptography + pynacl + typer": ["zenoh", "cryptography.hazmat.primitives.asymmetric.ed25519", "nacl.signing", "typer"],
    "config + clock + netem": ["vehicle_agent.config", "vehicle_agent.clock", "netem.channel"],
    "codec (numba)": ["vehicle_agent.codec.packet"],
    "collaboration layer": ["vehicle_agent.collaboration.layer"],
    "stack (perception, Kalman)": ["vehicle_agent.stack"],
    "runtime (rest)": ["vehicle_agent.runtime"],
}
LEARNED_GROUP = {"learned predictor (torch)": ["vehicle_agent.prediction.learned"]}
HEAVY = ("torch", "sklearn", "matplotlib", "pyarrow", "zarr", "scipy.optimize", "scipy.sparse", "scipy.special")

_PROBE = """
import importlib, json, sys
def hwm_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) / 1024.0
groups, steps = json.loads(sys.argv[1]), json.loads(sys.argv[3])
rows = [["interpreter", hwm_mb()]]
for name, modules in groups.items():
    for module in modules:
        importlib.import_module(module)
    rows.append([name, hwm_mb()])
from vehicle_agent import compiled
for step in steps:
    compiled.warm_up([step])
    rows.append([f"kernels: {step}", hwm_mb()])
heavy = [m for m in json.loads(sys.argv[2]) if m in sys.modules]
print(json.dumps({"rows": rows, "heavy": heavy}))
"""

CONFIGS = {
    "kf, fusion on": ("gp", None),
    "kf, fusion off": ("off", None),
    "lstm, fusion on": ("gp", "lstm"),
}


def import_rss(learned: bool, steps: list[str]) -> dict[str, object]:
    groups = GROUPS | (LEARNED_GROUP if learned else {})
    cmd = [sys.executable, "-P", "-c", _PROBE, json.dumps(groups), json.dumps(HEAVY), json.dumps(steps)]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)  # type: ignore[no-any-return]


def run_rss(fusion: str, predictor: str | None, seconds: float) -> list[float]:
    sys.path.insert(0, str(Path.cwd() / "tests" / "integration"))
    from support import builtin_excerpt

    with tempfile.TemporaryDirectory() as tmp:
        scene = builtin_excerpt(Path(tmp) / "scene.npz", seconds)
        cmd = [sys.executable, "-m", "launcher", "run", "--scenario", f"file:{scene}", "--mode", "lockstep"]
        cmd += ["--no-progress", "--fusion", fusion, "--out", str(Path(tmp) / "run")]
        if predictor is not None:
            fleet = Path(tmp) / "fleet.toml"
            fleet.write_text(f'[defaults]\nprediction = {{ kind = "{predictor}" }}\n')
            cmd += ["--fleet", str(fleet)]
        subprocess.run(cmd, check=True, capture_output=True)
        metrics = json.loads((Path(tmp) / "run" / "metrics.json").read_text())
        return [float(v["rss_mb"]) for v in metrics["vehicles"].values()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=3.0, help="length of the built-in excerpt each run plays")
    parser.add_argument("--skip-run", action="store_true", help="only the import part")
    args = parser.parse_args()
    for label, (fusion, predictor) in CONFIGS.items():
        steps = ["codec"] + (["collaboration", "gp-fusion"] if fusion != "off" else [])
        probe = import_rss(predictor is not None, steps)
        print(f"\nimport RSS ({label}), MB:")
        previous = 0.0
        for name, mb in probe["rows"]:  # type: ignore[attr-defined]
            print(f"  {name:32s} {mb:7.1f}  (+{mb - previous:5.1f})")
            previous = mb
        print(f"  heavy modules loaded: {', '.join(probe['heavy']) or 'none'}")  # type: ignore[arg-type]
    if args.skip_run:
        return 0
    print(f"\npeak RSS per agent in a {args.seconds:g} s lockstep run (metrics.json rss_mb), MB:")
    for label, (fusion, predictor) in CONFIGS.items():
        rss = run_rss(fusion, predictor, args.seconds)
        print(f"  {label:18s} max {max(rss):7.1f}  min {min(rss):7.1f}  ({len(rss)} agents)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

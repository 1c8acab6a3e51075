"""Behaviour unchanged? Run fixed scenarios in memory and hash each run database's deterministic rows.

    python bench/same_record.py --out /tmp/rec > before.json     # at the old commit
    python bench/same_record.py --out /tmp/rec --against before.json   # at the new one

It goes through ``run_cluster.py --in-memory`` and reads the SQLite file directly (every table
but ``deaths``, columns named ``*_time`` and ``meta`` keys ``wall_*`` left out, as
``deterministic_contents`` does), so it runs unchanged on either side of a refactoring that
moves modules. Exit 1 when a hash differs from ``--against``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TABLES = ("meta", "truth", "measurements", "estimates", "centralized", "events", "plans", "counters")

HYBRID = '[team]\nfusion = "hybrid"\n'
MOVING = ('[formation]\ninitial = "synthesized"\nsynthesize = true\nsteps = 3000\n'
          '[target]\nmodel = "ekf"\n[team]\nweights = "fastest"\n')
CASES = {
    "default": ([], None),
    "tccg-seed3": (["--strategy", "tccg", "--seed", "3"], None),
    "accg-n5-seed5": (["--strategy", "accg", "--n", "5", "--seed", "5"], None),
    "hybrid-greedy-seed7": (["--strategy", "greedy", "--seed", "7"], HYBRID),
    "synthesized-ekf-fastest-seed2": (["--strategy", "tccg", "--seed", "2", "--T", "120"], MOVING),
}


def digest(db: Path) -> dict[str, str]:
    """Table -> sha256 of its deterministic rows."""
    conn = sqlite3.connect(db)
    out = {}
    for name in TABLES:
        cols = [r[1] for r in conn.execute(f"PRAGMA table_info({name})") if not r[1].endswith("_time")]
        rows = conn.execute(f"SELECT {', '.join(cols)} FROM {name} ORDER BY 1, 2" if len(cols) > 1
                            else f"SELECT {cols[0]} FROM {name} ORDER BY 1").fetchall()
        if name == "meta":
            rows = [r for r in rows if not str(r[0]).startswith("wall_")]
        out[name] = hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]
    conn.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--against", type=Path)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    hashes = {}
    for name, (flags, toml) in CASES.items():
        out = args.out / name
        extra = []
        if toml:
            f = args.out / f"{name}.toml"
            f.write_text(toml)
            extra = ["--scenario", str(f)]
        # --overwrite: the usage above runs this twice into the same --out (before and after a change)
        subprocess.run([sys.executable, str(ROOT / "run_cluster.py"), "--in-memory", "--quiet", "--out", str(out),
                        "--overwrite", *extra, *flags], check=True, stdout=subprocess.DEVNULL)
        hashes[name] = digest(out / "run.sqlite")
    print(json.dumps(hashes, indent=1))
    if args.against:
        before = json.loads(args.against.read_text())
        bad = {k: [t for t in TABLES if before.get(k, {}).get(t) != hashes[k][t]] for k in hashes}
        bad = {k: v for k, v in bad.items() if v}
        print("identical" if not bad else f"DIFFERENT (run: tables): {bad}", file=sys.stderr)
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())

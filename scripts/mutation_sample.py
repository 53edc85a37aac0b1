#!/usr/bin/env python
"""A sampled cosmic-ray mutation run over ``litevggt/merge/`` (the method and the adapter).

cosmic-ray generates every mutant of the merge modules (about 3,750); running the merge tests on all
of them would take about 11 hours on 2 cores, so this script draws a seeded uniform sample, runs it
on a copy of the tree (the working tree is never mutated) and writes which mutants survived, with
their diffs, as JSON. Surviving mutants are either equivalent (type annotations, which
``from __future__ import annotations`` never evaluates; error-message text; a device-type
comparison that only differs on devices other than cpu/cuda) or a missing test: add the test, then
rerun with the same seed.

    pip install cosmic-ray
    python scripts/mutation_sample.py --sample 60 --seed 0 --out benchmarks/mutation_cosmic_ray.json   # ~15 min

The CI-sized check is ``scripts/mutation_check.py`` (a fixed list of mutants that change outputs).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = ["plan.py", "attention.py", "patch.py", "ga.py", "config.py", "official.py"]
TESTS = ["tests/test_merge_reference.py", "tests/test_merge_math.py", "tests/test_lite.py",
         "tests/test_official_plans.py"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sample", type=int, default=60, help="mutants to run (drawn uniformly)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/mutation_cosmic_ray.json")
    args = ap.parse_args(argv)
    if shutil.which("cosmic-ray") is None:
        raise SystemExit("cosmic-ray is not installed: pip install cosmic-ray")
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="litevggt-mut-") as tmp:
        tree = Path(tmp) / "tree"
        tree.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", "HEAD"], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        mods = [f"src/litevggt/merge/{m}" for m in MODULES if (tree / "src/litevggt/merge" / m).exists()]
        cmd = (f"env PYTHONPATH={tree / 'src'} OMP_NUM_THREADS=1 {sys.executable} -m pytest -x -q "
               f"-p no:cacheprovider {' '.join(TESTS)}")
        (tree / "cr.toml").write_text(
            "[cosmic-ray]\n" f"module-path = {json.dumps(mods)}\n" "timeout = 300.0\n" "excluded-modules = []\n"
            f"test-command = {json.dumps(cmd)}\n\n[cosmic-ray.distributor]\nname = \"local\"\n")
        db = tree / "session.sqlite"
        subprocess.run(["cosmic-ray", "init", "cr.toml", str(db)], cwd=tree, check=True)
        con = sqlite3.connect(db)
        ids = [r[0] for r in con.execute("select job_id from work_items order by job_id")]
        keep = set(random.Random(args.seed).sample(ids, min(args.sample, len(ids))))
        drop = [(i,) for i in ids if i not in keep]
        con.executemany("delete from work_items where job_id=?", drop)
        con.executemany("delete from mutation_specs where job_id=?", drop)
        con.commit()
        subprocess.run(["cosmic-ray", "exec", "cr.toml", str(db)], cwd=tree, check=True)
        rows = con.execute(
            "select s.module_path, s.operator_name, s.start_pos_row, r.test_outcome, r.diff "
            "from mutation_specs s join work_results r on s.job_id = r.job_id").fetchall()
    results = [{"module": m, "operator": op, "line": line, "outcome": out, "diff": diff}
               for m, op, line, out, diff in rows]
    survived = [r for r in results if "SURVIVED" in r["outcome"]]
    record = {"command": "python scripts/mutation_sample.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "mutants_total": len(ids), "sampled": len(results), "seed": args.seed, "tests": TESTS,
              "killed": sum("KILLED" in r["outcome"] for r in results), "survived": len(survived),
              "elapsed_s": time.time() - t0, "survivors": survived}
    Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    print(f"{record['killed']} of {len(results)} sampled mutants killed; {len(survived)} survived (see {args.out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

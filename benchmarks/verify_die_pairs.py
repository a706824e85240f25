"""Every die pair of the CSV demo and of generated cohorts, with each material preset: the
die checks (thickness, parting slope, forming strain and the rest), one line per die pair.

Runs ``run_study`` (no report, no leave-one-out, one process) on the demo-csv study and on
cohorts of ``prebent_cad.testing.synthetic.make_cohort(seed=...)``, each with a ``[die]`` table
per material, into OUT/<cohort>-<material>/out. Slow (a few minutes per cohort and material on
two cores): a verification for the die design, not a test.

    python benchmarks/verify_die_pairs.py OUT [COHORTS: demo,11,23] [MATERIALS: Ti-6Al-4V,CoCr,316L]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from prebent_cad import run_study
from prebent_cad.testing.synthetic import make_cohort, write_study

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "demo-csv"


def demo_study(folder: Path, table: str) -> Path:
    text = (FIXTURE / "study.toml").read_text(encoding="utf-8")
    text = text.replace('centreline = "rods/', f'centreline = "{(FIXTURE / "rods").as_posix()}/')
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "study.toml"
    path.write_text(text + "\n" + table, encoding="utf-8")
    return path


def main() -> None:
    root = Path(sys.argv[1])
    cohorts = sys.argv[2].split(",") if len(sys.argv) > 2 else ["demo", "11", "23"]
    materials = sys.argv[3].split(",") if len(sys.argv) > 3 else ["Ti-6Al-4V", "CoCr", "316L"]
    for cohort in cohorts:
        for material in materials:
            table = f'[die]\nmaterial = "{material}"\n'
            folder = root / f"{cohort}-{material}"
            study = demo_study(folder, table) if cohort == "demo" else write_study(folder, make_cohort(seed=int(cohort)), extra=table)
            start = time.time()
            result = run_study(study, folder / "out", report=False, leave_one_out=False, jobs=1)
            for name in sorted(result.summary["die"]["standard_rods"]):
                data = json.loads((folder / "out" / "standard_rods" / f"{name}-die.json").read_text(encoding="utf-8"))
                checks = {c["name"]: c for c in data["checks"]["checks"]}
                value = {k: checks.get(k, {}).get("value") for k in ("thickness", "parting_slope", "forming_strain")}
                failed = [k for k, c in checks.items() if c["passed"] is not True]
                print(f"{cohort:5s} {material:10s} {name}: thickness {value['thickness']} mm, slope {value['parting_slope']} deg, "
                      f"strain {value['forming_strain']}, failed {failed}", flush=True)
            print(f"{cohort} {material}: {time.time() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()

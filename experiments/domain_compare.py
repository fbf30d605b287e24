"""Score the domain check's test part with several calibrations: how an earlier ``domain.json``
does on the same scenes and photo uses as the shipped one.

The test part is built as ``experiments/domain_calibration.py`` builds it (same roots, photos,
``--variants``, ``--seed`` and ``--limit`` give the same items), measured once, and scored with the
calibration of each ``--calibration`` folder (its ``domain.json`` and nets). An earlier one from
the repository's history:

    mkdir -p OLD && git show REV:assets/default-model/domain.json > OLD/domain.json
    git show REV:assets/default-model/domain-net.safetensors > OLD/domain-net.safetensors
    git show REV:assets/default-model/domain-detail-net.safetensors > OLD/domain-detail-net.safetensors  # version 5
    python experiments/domain_compare.py --test DIR... --novel DIR... --test-photos DIR \\
        --calibration OLD assets/default-model --report docs/experiments/domain-check-compare.json

Only calibrations this anomsynth reads (``domain.json`` versions 4 and 5) can be compared.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from domain_calibration import add_test_part_arguments, items_of_test_part, measure, report, verdicts  # noqa: E402

from anomsynth.domain import load_domain_calibration  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibration", nargs="+", type=Path, required=True,
                        help="folders with a domain.json (and its nets)")
    add_test_part_arguments(parser)
    parser.add_argument("--report", type=Path, help="write the figures here (JSON)")
    args = parser.parse_args()
    calibrations = {str(folder): load_domain_calibration(folder) for folder in args.calibration}
    missing = [name for name, c in calibrations.items() if c is None]
    if missing:
        raise SystemExit(f"no domain.json in {', '.join(missing)}")
    items, _ = items_of_test_part(args.test, args.novel, args.test_photos, args.variants, args.seed, args.limit)
    measured = measure(items, args.model, args.workers, args.threads)
    figures = {}
    for name, calibration in calibrations.items():
        out, scores = verdicts(calibration, measured)
        figures[name] = {"threshold": calibration.threshold, **report(out, scores, measured["records"])}
        rates = {k: f"{v['k']}/{v['n']}" for k, v in figures[name].items() if isinstance(v, dict) and "rate" in v}
        print(name, json.dumps(rates))
    if args.report:
        command = "python experiments/domain_compare.py " + " ".join(sys.argv[1:])
        args.report.write_text(json.dumps({"made_by": command, **figures}, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""The benchmark's --json output has the keys the issue names (its figures are not asserted)."""

import importlib.util
import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_ekf_scaling_json_has_the_issue_keys(capsys) -> None:
    spec = importlib.util.spec_from_file_location(
        "ekf_scaling_bench", ROOT / "benchmarks" / "ekf_scaling.py"
    )
    assert spec is not None and spec.loader is not None, "benchmarks/ekf_scaling.py not found"
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--json", "--sizes", "10", "100", "150"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"rows", "exponent"}
    assert [r["n"] for r in out["rows"]] == [10, 100, 150]
    for r in out["rows"]:
        assert set(r) == {"n", "observations", "ms_per_step", "dense_ms_per_step"}
        assert r["observations"] == max(1, r["n"] // 5)
        assert r["ms_per_step"] > 0 and r["dense_ms_per_step"] > 0
    assert math.isfinite(out["exponent"])

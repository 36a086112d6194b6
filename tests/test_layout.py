"""The layering: import arrows point one way (read from the source, not from a run)."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Inside ssd_jax, a module may import only from its own part or from parts of a lower rank.
RANK = {"runtime": 0, "configs": 1, "sizes": 1, "ops": 1, "depth": 1, "synthetic": 1, "sampling": 2, "models": 2, "variants": 2,
        "params": 3,
        "checkpoint": 4, "model": 4, "marigold": 5, "methods": 6, "training": 6, "pipeline": 7,
        "infer": 8, "demo": 8, "export": 8, "serving": 0}


def imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    package = list(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def part(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "ssd_jax" and len(parts) > 1 else None


def test_ssd_jax_imports_no_torch_and_nothing_above_it():
    bad = []
    for path in sorted((ROOT / "ssd_jax").rglob("*.py")):
        top = {m.split(".")[0] for m in imports(path)}
        bad += [f"{path.relative_to(ROOT)} imports {t}" for t in
                sorted(top & {"torch", "diffusers", "transformers", "convert", "train", "eval", "speed", "tests"})]
    assert not bad, bad


def test_inside_ssd_jax_arrows_point_down():
    bad = []
    for path in sorted((ROOT / "ssd_jax").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("").parts
        if rel[-1] == "__init__" and len(rel) == 2:
            continue  # the package's public API re-exports from everywhere
        own = rel[1]
        for m in imports(path):
            target = part(m)
            if target is None or target == own or target not in RANK:
                continue
            if RANK[target] >= RANK[own]:
                bad.append(f"{'/'.join(rel)} -> {m}")
    assert not bad, bad
    assert set(RANK) >= {p.stem if p.is_file() else p.name for p in (ROOT / "ssd_jax").iterdir()
                         if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())}


# The top-level packages and the only ones each may import (ssd_jax's own rule is above). The torch
# references live in convert: the speed harness times against them, the accuracy benchmarks never do.
MAY_IMPORT = {
    "ssd_jax": set(),
    "convert": {"ssd_jax"},
    "train": {"ssd_jax"},
    "eval": {"ssd_jax"},
    "speed": {"ssd_jax", "convert"},
}


def test_each_top_level_package_imports_only_the_ones_below_it():
    bad = []
    for package, allowed in MAY_IMPORT.items():
        others = set(MAY_IMPORT) - allowed - {package}
        for path in sorted((ROOT / package).rglob("*.py")):
            bad += [f"{path.relative_to(ROOT)} imports {m}" for m in sorted(imports(path))
                    if m.split(".")[0] in others | {"tests"}]
    assert not bad, bad
    packages = {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists() and p.name != "tests"}
    assert packages == set(MAY_IMPORT), packages


def test_the_inference_api_loads_without_torch():
    code = ("import sys, ssd_jax, ssd_jax.infer, ssd_jax.pipeline; from ssd_jax import Pipeline; "
            "bad = [m for m in ('torch', 'diffusers', 'transformers') if m in sys.modules]; print(bad); "
            "sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_core_tests_import_only_the_core():
    """A test module marked ``core`` runs in CI's venv without torch and the extras
    (``pip install -e ".[test]"``): it may import ssd_jax and the core's dependencies only."""
    outside = {"torch", "diffusers", "transformers", "grain", "h5py", "tensorboardX", "tqdm", "helpers",
               *(set(MAY_IMPORT) - {"ssd_jax"})}
    core = [p for p in sorted((ROOT / "tests").glob("test_*.py")) if "pytestmark = pytest.mark.core" in p.read_text()]
    assert {p.name for p in core} >= {"test_core.py", "test_docs.py"}
    bad = [f"{p.name} imports {m}" for p in core for m in sorted(imports(p)) if m.split(".")[0] in outside]
    assert not bad, bad

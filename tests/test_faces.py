"""Package faces resolve, stay light, and the layers import only downwards."""

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("package", ["acob", "stream", "robots", "envs"])
def test_every_exported_name_resolves(package):
    mod = __import__(package)
    assert mod.__all__ and len(set(mod.__all__)) == len(mod.__all__)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, name
    assert set(mod.__all__) <= set(dir(mod))


def test_face_names_are_the_submodules_objects():
    import acob.atomic
    import acob.learner
    import stream.context_store
    from acob import Learner, atomic_write
    from stream import ContextStore

    assert (Learner, atomic_write, ContextStore) == (
        acob.learner.Learner,
        acob.atomic.atomic_write,
        stream.context_store.ContextStore,
    )
    with pytest.raises(AttributeError):
        acob.no_such_name  # noqa: B018


def test_light_submodules_do_not_load_jax():
    code = "import sys, acob.atomic, stream.demos; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"


def _imported_packages(package):
    for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(dirpath, f)
                for node in ast.walk(ast.parse(open(path).read())):
                    if isinstance(node, ast.Import):
                        yield from ((path, a.name.split(".")[0]) for a in node.names)
                    elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                        yield path, node.module.split(".")[0]


@pytest.mark.parametrize(
    "package,forbidden",
    [
        ("acob", {"stream", "envs", "robots", "experiments"}),
        ("stream", {"experiments"}),
        ("envs", {"acob", "stream", "experiments"}),
        ("robots", {"acob", "envs", "stream", "experiments"}),
    ],
)
def test_layers_import_only_downwards(package, forbidden):
    bad = [(os.path.relpath(p, ROOT), m) for p, m in _imported_packages(package) if m in forbidden]
    assert not bad


def test_no_module_imports_another_modules_private_names():
    """Shared helpers live where both users can import them by their public names (the tasks'
    expert primitives in envs/experts.py, rigid-body helpers in envs/geometry.py)."""
    bad = []
    for package in ("acob", "stream", "envs", "robots", "experiments"):
        for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
            for f in (f for f in files if f.endswith(".py")):
                path = os.path.join(dirpath, f)
                for node in ast.walk(ast.parse(open(path).read())):
                    if isinstance(node, ast.ImportFrom):
                        names = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                        bad += [(os.path.relpath(path, ROOT), node.module, n) for n in names]
    assert not bad


def test_importing_the_packages_prints_nothing():
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = "import envs, stream.task_io, experiments.pipeline"
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=300,
        env=dict(os.environ, PYTHONPATH=root, JAX_PLATFORMS="cpu"),
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "warp" not in (r.stdout + r.stderr).lower(), r.stdout + r.stderr  # mujoco-mjx's Warp probe is quiet

"""Every write of a file under ``src/kvd`` goes through :mod:`kvd.atomic`, or is listed here.

An AST scan of every module finds the calls that create or replace a file in place:
``Path.write_text`` / ``write_bytes``, ``open`` / ``Path.open`` with a mode that writes
(``w``, ``x`` or ``+``; append mode only adds to a log and is not scanned), ``os.replace`` /
``os.rename`` / ``Path.replace`` / ``rename``, ``json.dump``, ``pickle.dump``, ``np.save*``,
``torch.save``, ``cv2.imwrite``, ``savefig``, ``yaml.dump`` to a stream and ``shutil`` copies.
A call that writes into the handle of a ``with atomic_write(...) as handle`` block, or
``kvd.atomic``'s own functions, is atomic. Every other call must be listed below, either as
a file kvd does not trust (with the reason) or as a known in-place write of a trusted file
still to be fixed; and every listed entry must still be found, so the lists cannot go stale.
Issue 33, item 8.
"""

from __future__ import annotations

import ast
from pathlib import Path

import kvd

ROOT = Path(kvd.__file__).parent

# (module, function, call): why writing it in place is fine (nobody trusts it afterwards).
NOT_TRUSTED = {
    ("atomic.py", "atomic_write", "os.replace"): "the implementation",
    ("atomic.py", "commit_temp_file", "open"): "the implementation (fsync of a finished file)",
    ("atomic.py", "commit_temp_file", "os.replace"): "the implementation",
    ("agents/run_folder.py", "trim_partial_last_line", ".open"): "truncates a cut row of a log",
    ("agents/train.py", "restore_evaluations", "shutil.move"): "moves a damaged file aside",
    ("config/io.py", "parse", "yaml.safe_dump"): "a temporary file, read once",
    ("cli/demo.py", "run_demo", "cv2.imwrite"): "an image for people",
    ("cli/knowledge.py", "draw_knowledge", ".savefig"): "a figure",
    ("cli/perception_seg.py", "_segment", "cv2.imwrite"): "a mask for people",
    ("cli/sim.py", "_plot", ".savefig"): "a figure",
    ("evaluation/plots.py", "plot_training_curves", ".savefig"): "a figure",
    ("evaluation/plots.py", "plot_evaluations", ".savefig"): "a figure",
    ("evaluation/plots.py", "plot_trajectories", ".savefig"): "a figure",
    ("evaluation/policy_eval.py", "evaluate_policy.save_background", "cv2.imwrite"): "a figure",
    ("evaluation/video.py", "FrameRecorder.add", "cv2.imwrite"): "video frames for people",
    ("evaluation/reproduce/backends.py", "_check_node", ".write_text"): "a writability probe",
    ("evaluation/reproduce/backends.py", "RayBackend.check_writable", ".write_text"): "a probe",
    ("evaluation/reproduce/driver.py", "_check_writable", ".write_text"): "a writability probe",
    ("perception/tip/yolo.py", "_install_fonts", "shutil.copyfile"): "a font for the plots",
    ("sim/_numba_cache.py", "check", ".write_text"): "a cache stamp; a bad one drops the cache",
}

# Known in-place writes of files kvd reads back, to be moved to kvd.atomic by their owners
# (evaluation/ and perception/: other work in progress; cli/ and hardware/camera.py: not in
# issue 33's list). Remove an entry when its module is fixed; the test then keeps it fixed.
IN_PLACE_TO_FIX = {
    ("perception/tip/finetune.py", "write_labelled_dataset", "cv2.imwrite"),
    ("perception/tip/finetune.py", "write_labelled_dataset", ".write_text"),
    ("perception/tip/finetune.py", "mine_hard_negatives", "cv2.imwrite"),
    ("perception/tip/finetune.py", "mine_hard_negatives", ".write_text"),
    ("perception/tip/dataset.py", "write_yolo_dataset", "cv2.imwrite"),
    ("perception/tip/dataset.py", "write_yolo_dataset", ".write_text"),
    ("perception/labels/formats.py", "write_png_mask", "cv2.imwrite"),
    ("perception/labels/formats.py", "write_yolo", ".write_text"),
    ("perception/labels/formats.py", "write_coco", ".write_text"),
    ("perception/labels/formats.py", "write_labelme", ".write_text"),
}

_MODULE_CALLS = {
    ("json", "dump"),
    ("pickle", "dump"),
    ("np", "save"),
    ("np", "savez"),
    ("np", "savez_compressed"),
    ("torch", "save"),
    ("cv2", "imwrite"),
    ("os", "replace"),
    ("os", "rename"),
    ("shutil", "copy"),
    ("shutil", "copy2"),
    ("shutil", "copyfile"),
    ("shutil", "move"),
    ("yaml", "dump"),
    ("yaml", "safe_dump"),
}
_BY_NAME = {".write_text", ".write_bytes", "open", ".open", "os.replace", "os.rename"}
_BY_NAME |= {".replace", ".rename", "shutil.copy", "shutil.copy2", "shutil.copyfile"}
_BY_NAME |= {"shutil.move", "cv2.imwrite"}


def _call_name(node: ast.Call) -> str | None:
    """The kind of file write ``node`` is, or None."""
    f = node.func
    if isinstance(f, ast.Name):
        return "open" if f.id == "open" and _writes(node.args[1:], node.keywords) else None
    if not isinstance(f, ast.Attribute):
        return None
    base = f.value.id if isinstance(f.value, ast.Name) else None
    if base == "atomic":
        return None  # kvd.atomic.write_text / write_bytes / write_json / torch_save
    if (base, f.attr) in _MODULE_CALLS:
        if base == "yaml" and len(node.args) < 2 and all(k.arg != "stream" for k in node.keywords):
            return None  # returns the text
        return f"{base}.{f.attr}"
    if f.attr in ("write_text", "write_bytes", "savefig"):
        return f".{f.attr}"
    if f.attr == "open":
        return ".open" if _writes(node.args, node.keywords) else None
    if f.attr in ("replace", "rename") and len(node.args) == 1 and not node.keywords:
        return None if base == "dataclasses" else f".{f.attr}"  # str.replace takes two
    return None


def _writes(args: list[ast.expr], keywords: list[ast.keyword]) -> bool:
    mode = args[0] if args else next((k.value for k in keywords if k.arg == "mode"), None)
    text = mode.value if isinstance(mode, ast.Constant) else None
    return isinstance(text, str) and any(c in text for c in "wx+")


def direct_writes(path: Path) -> set[tuple[str, str, str]]:
    """(module, function, call) of every in-place file write in ``path``."""
    found: set[tuple[str, str, str]] = set()
    module = path.relative_to(ROOT).as_posix()

    class Visitor(ast.NodeVisitor):
        def __init__(self) -> None:
            self.scope: list[str] = []
            self.handles: list[set[str]] = [set()]

        def visit_FunctionDef(self, node: ast.FunctionDef | ast.AsyncFunctionDef) -> None:
            self.scope.append(node.name)
            self.handles.append(set())
            self.generic_visit(node)
            self.handles.pop()
            self.scope.pop()

        visit_AsyncFunctionDef = visit_FunctionDef  # type: ignore[assignment]

        def visit_ClassDef(self, node: ast.ClassDef) -> None:
            self.scope.append(node.name)
            self.generic_visit(node)
            self.scope.pop()

        def visit_With(self, node: ast.With) -> None:
            for item in node.items:
                call = item.context_expr
                if isinstance(call, ast.Call) and isinstance(item.optional_vars, ast.Name):
                    f = call.func
                    name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                    if name == "atomic_write":
                        self.handles[-1].add(item.optional_vars.id)
            self.generic_visit(node)

        def visit_Call(self, node: ast.Call) -> None:
            what = _call_name(node)
            if what is not None and what not in _BY_NAME:
                args = [*node.args, *(k.value for k in node.keywords)]
                handles = set().union(*self.handles)
                if any(isinstance(a, ast.Name) and a.id in handles for a in args):
                    what = None  # into an atomic_write handle
            if what is not None:
                found.add((module, ".".join(self.scope) or "<module>", what))
            self.generic_visit(node)

    Visitor().visit(ast.parse(path.read_text(encoding="utf-8"), str(path)))
    return found


def _all_direct_writes() -> set[tuple[str, str, str]]:
    found: set[tuple[str, str, str]] = set()
    for path in sorted(ROOT.rglob("*.py")):
        found |= direct_writes(path)
    return found


def test_no_new_direct_write_of_a_file():
    unlisted = _all_direct_writes() - set(NOT_TRUSTED) - IN_PLACE_TO_FIX
    assert not unlisted, (
        "written in place, not through kvd.atomic (use kvd.atomic.write_text / write_json / "
        f"write_bytes / atomic_write, or list it with a reason): {sorted(unlisted)}"
    )


def test_the_lists_name_only_writes_that_exist():
    found = _all_direct_writes()
    stale = (set(NOT_TRUSTED) | IN_PLACE_TO_FIX) - found
    assert not stale, f"listed but no longer found (fixed? remove them from the list): {stale}"


def test_the_files_of_issue_33_item_8_are_atomic():
    fixed = {"console/session.py", "console/trials.py", "hardware/recording.py", "phantom/pool.py"}
    listed = {m for m, _, _ in set(NOT_TRUSTED) | IN_PLACE_TO_FIX}
    assert not fixed & listed
    assert not {w for w in _all_direct_writes() if w[0] in fixed}


def test_the_scan_finds_each_kind_of_direct_write(tmp_path, monkeypatch):
    """The scanner itself: each kind is found, the atomic forms are not."""
    source = tmp_path / "mod.py"
    source.write_text(
        "import json, os\n"
        "from kvd import atomic\n"
        "from kvd.atomic import atomic_write\n"
        "def bad(p, d):\n"
        "    p.write_text('x')\n"
        "    open(p, 'w').write('x')\n"
        "    os.replace(p, p)\n"
        "    json.dump(d, open(p, 'wb'))\n"
        "    fig.savefig(p)\n"
        "def good(p, d):\n"
        "    atomic.write_text(p, 'x')\n"
        "    open(p).read()\n"
        "    'a'.replace('a', 'b')\n"
        "    with atomic_write(p, 'w') as h:\n"
        "        json.dump(d, h)\n"
        "        fig.savefig(h)\n",
        encoding="utf-8",
    )
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    assert direct_writes(source) == {
        ("mod.py", "bad", ".write_text"),
        ("mod.py", "bad", "open"),
        ("mod.py", "bad", "os.replace"),
        ("mod.py", "bad", "json.dump"),
        ("mod.py", "bad", ".savefig"),
    }

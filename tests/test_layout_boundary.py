"""The package boundaries the layout promises, checked on the source tree.

- ``ibvs_ilqg_ros.core``, ``.perception`` and ``.common`` are ROS-free: every module imports in a
  Python where ``rclpy`` cannot be imported.
- ``ibvs_sim_ros`` uses of ``ibvs_ilqg_ros`` only the shared surface (``common``) and the node
  plumbing (``node_support``).
- Scripts are programs, not a library: no script imports another script, no test imports one;
  what they share lives in ``ibvs_ilqg_ros.tools``.
- ``install_requires`` names every third-party module the ROS-free subpackages import.
"""

from __future__ import annotations

import ast
import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

ROS_FREE = ('core', 'perception', 'common')
PKG_SRC = REPO / 'ibvs_ilqg_ros' / 'ibvs_ilqg_ros'
SIM_SRC = REPO / 'ibvs_sim_ros' / 'ibvs_sim_ros'
SCRIPTS = REPO / 'scripts'
TESTS = REPO / 'tests'

# Runs in a fresh interpreter: a finder placed first on sys.meta_path refuses rclpy (and its
# submodules) before anything is imported, then every module of the ROS-free subpackages is
# imported, enumerated with pkgutil so that new modules are covered without editing this test.
NO_RCLPY = r"""
import importlib, importlib.abc, json, pkgutil, sys

class NoRclpy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == 'rclpy' or name.startswith('rclpy.'):
            raise ImportError(f'{name} is not importable in this test')
        return None

sys.meta_path.insert(0, NoRclpy())
try:
    import rclpy  # noqa: F401
except ImportError:
    pass
else:
    raise SystemExit('the rclpy blocker did not work')
imported, failed = [], {}
for sub in sys.argv[1:]:
    pkg = importlib.import_module(f'ibvs_ilqg_ros.{sub}')
    names = [pkg.__name__] + [
        m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=pkg.__name__ + '.')
    ]
    for name in names:
        try:
            importlib.import_module(name)
            imported.append(name)
        except Exception as exc:  # reported, not raised: the test lists every offender
            failed[name] = f'{type(exc).__name__}: {exc}'
loaded = any(m == 'rclpy' or m.startswith('rclpy.') for m in sys.modules)
print(json.dumps({'imported': imported, 'failed': failed, 'rclpy_loaded': loaded}))
"""


def modules_of(src: Path) -> list[Path]:
    return sorted(p for p in src.rglob('*.py') if '__pycache__' not in p.parts)


def imported_names(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every absolute import in a file; ``from a.b import c`` gives ``a.b.c``
    as well as ``a.b``, so that importing a subpackage by name is seen too."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
            out += [(node.lineno, f'{node.module}.{a.name}') for a in node.names]
    return out


def test_ros_free_subpackages_import_without_rclpy():
    proc = subprocess.run(
        [sys.executable, '-c', NO_RCLPY, *ROS_FREE],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO / 'tests',  # not the repo root: import the installed packages, like a user
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res['failed'] == {}, res['failed']
    assert not res['rclpy_loaded']
    expected = {
        'ibvs_ilqg_ros.' + '.'.join(p.relative_to(PKG_SRC).with_suffix('').parts)
        for sub in ROS_FREE
        for p in modules_of(PKG_SRC / sub)
    }
    expected = {n.removesuffix('.__init__') for n in expected}
    # the installed wheel holds the same modules as the source tree (env.sh reinstalls it)
    assert set(res['imported']) == expected


@pytest.mark.parametrize('sub', ROS_FREE)
def test_ros_free_sources_do_not_name_rclpy_or_ros_messages(sub):
    """The same boundary read from the source: no import of rclpy or of a ROS message package."""
    ros = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'ament_index_python')
    bad = [
        f'{p.relative_to(REPO)}:{line} imports {name}'
        for p in modules_of(PKG_SRC / sub)
        for line, name in imported_names(p)
        if name.split('.')[0] in ros or name.split('.')[0].endswith('_msgs')
    ]
    assert bad == []


def test_sim_uses_only_the_shared_surface_of_the_controller_package():
    allowed = ('ibvs_ilqg_ros.common', 'ibvs_ilqg_ros.node_support')
    bad = []
    for p in modules_of(SIM_SRC):
        for line, name in imported_names(p):
            if name.split('.')[0] != 'ibvs_ilqg_ros':
                continue
            ok = any(name == a or name.startswith(a + '.') for a in allowed)
            # ``from ibvs_ilqg_ros import common`` names the package itself; its members decide
            if not ok and name != 'ibvs_ilqg_ros':
                bad.append(f'{p.relative_to(REPO)}:{line} imports {name}')
    assert bad == []
    # the test can fail: the simulator does import from the shared surface
    assert any(
        name.startswith('ibvs_ilqg_ros.common')
        for p in modules_of(SIM_SRC)
        for _, name in imported_names(p)
    )


def script_imports(path: Path) -> list[str]:
    """Imports of a script's module name, and ``sys.path`` edits that put scripts/ on it."""
    scripts = {p.stem for p in SCRIPTS.glob('*.py')}
    bad = sorted(
        {
            f'{path.relative_to(REPO)}:{line} imports script {name.split(".")[0]}'
            for line, name in imported_names(path)
            if name.split('.')[0] in scripts
        }
    )
    if re.search(r"sys\.path\.(?:insert|append)\([^)]*['\"]scripts['\"]", path.read_text()):
        bad.append(f'{path.relative_to(REPO)} puts scripts/ on sys.path')
    return bad


def test_no_script_imports_another_script():
    bad = [b for p in sorted(SCRIPTS.glob('*.py')) for b in script_imports(p)]
    assert bad == []


def test_no_test_imports_a_script():
    bad = [b for p in sorted(TESTS.glob('*.py')) for b in script_imports(p)]
    assert bad == []


def test_the_script_import_check_can_fail(tmp_path):
    fake = tmp_path / 'uses_a_script.py'
    fake.write_text(
        "import sys\nsys.path.insert(0, str(ROOT / 'scr" + "ipts'))\nfrom run_demo import x\n"
    )
    orig = REPO
    try:
        globals()['REPO'] = tmp_path  # relative_to needs a common root
        assert len(script_imports(fake)) == 2
    finally:
        globals()['REPO'] = orig


def requirement_names(dist: str) -> set[str]:
    reqs = importlib.metadata.requires(dist) or []
    return {
        r.split(';')[0]
        .split('[')[0]
        .split('=')[0]
        .split('>')[0]
        .split('<')[0]
        .strip()
        .lower()
        .replace('_', '-')
        for r in reqs
        if 'extra ==' not in r
    }


# top-level import name -> distribution name on PyPI
DISTRIBUTION = {
    'cv2': 'opencv-python-headless',
    'yaml': 'pyyaml',
    'numpy': 'numpy',
    'numba': 'numba',
}


def test_install_requires_covers_the_runtime_imports():
    """A pip user of the ROS-free core gets what it imports (rclpy comes from ROS, not PyPI)."""
    stdlib = set(sys.stdlib_module_names)
    third_party = (
        {
            name.split('.')[0]
            for sub in ROS_FREE
            for p in modules_of(PKG_SRC / sub)
            for _, name in imported_names(p)
        }
        - stdlib
        - {'ibvs_ilqg_ros', '__future__'}
    )
    assert third_party, 'the core imports numpy at least'
    unknown = third_party - set(DISTRIBUTION)
    assert unknown == set(), f'add the PyPI name of {unknown} to DISTRIBUTION and setup.py'
    need = {DISTRIBUTION[m] for m in third_party}
    assert need <= requirement_names('ibvs_ilqg_ros')
    assert {'numpy', 'opencv-python-headless', 'pyyaml'} <= requirement_names('ibvs_ilqg_ros')
    assert {'ibvs-ilqg-ros', 'numpy', 'opencv-python-headless'} <= requirement_names('ibvs_sim_ros')


def tracked_text_files() -> list[Path]:
    out = subprocess.run(
        ['git', 'ls-files', '*.py', '*.md', '*.yaml', '*.xml', '*.cfg', '*.toml', '.ci/*'],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return [REPO / p for p in out if (REPO / p).is_file()]


def spec_sections() -> set[int]:
    text = (REPO / 'docs' / 'spec.md').read_text()
    return {int(m) for m in re.findall(r'^## (\d+)\. ', text, flags=re.M)}


def cited_sections(text: str) -> list[int]:
    """Section numbers of every "spec.md §n" citation: "§2-5", "§1 and §7", "§1, 7" too."""
    out = []
    for m in re.finditer(r'spec\.md (§\d+(?:\s*(?:-|,|and)\s*§?\d+)*)', text):
        nums = [int(n) for n in re.findall(r'\d+', m.group(1))]
        if '-' in m.group(1) and len(nums) == 2:
            nums = list(range(nums[0], nums[1] + 1))
        out += nums
    return out


def test_spec_keeps_the_cited_section_numbers():
    sections = spec_sections()
    assert set(range(1, 13)) <= sections, sorted(sections)
    bad = []
    for p in tracked_text_files():
        for n in cited_sections(p.read_text(errors='replace')):
            if n not in sections:
                bad.append(f'{p.relative_to(REPO)} cites docs/spec.md §{n}')
    assert bad == []
    assert cited_sections('docs/spec.md §2-5 and docs/spec.md §1 and §7') == [2, 3, 4, 5, 1, 7]


PATH_RE = re.compile(
    r'(?<![\w/.])((?:ibvs_ilqg_ros|ibvs_sim_ros|scripts|tests|docs)/[\w/.-]*\w\.(?:py|md|yaml|json|png))'
)


def test_every_cited_repository_path_exists():
    """Every repository path named in code, docs, yaml or xml (a module, a document) exists."""
    bad = []
    for p in tracked_text_files():
        for m in PATH_RE.finditer(p.read_text(errors='replace')):
            path = m.group(1)
            if '*' in path or '<' in path:
                continue
            pkg = path.split('/')[0]
            # a path inside the Python package may leave out the outer package folder
            in_pkg = REPO / pkg / path if pkg in ('ibvs_ilqg_ros', 'ibvs_sim_ros') else None
            if not (REPO / path).exists() and not (in_pkg and in_pkg.exists()):
                bad.append(f'{p.relative_to(REPO)}: {path}')
    assert bad == []


# A reference names a file of the repository or an equation of the paper, never a tracker's
# numbered tickets or its wording, nor a path outside the repository. The patterns are built
# from pieces so that this file does not match itself.
TRACKER = re.compile(
    '|'.join(
        (
            r'(?<![a-z])issues?[ _#]*\d+',
            r'(?<![a-z])the[ _]' + 'issue',
            r'(?<![a-z])must[ _]' + 'show',
            r'\bSPEC \d',
            r'\.\./' + 'shared',
            '/work/' + 'shared',
        )
    ),
    re.I,
)


def test_no_tracker_vocabulary_nor_outside_paths():
    bad = [
        f'{p.relative_to(REPO)}:{i}: {line.strip()[:80]}'
        for p in tracked_text_files()
        for i, line in enumerate(p.read_text(errors='replace').splitlines(), 1)
        if TRACKER.search(line)
    ]
    assert bad == []
    assert TRACKER.search('as_the_' + 'issue_requires') and TRACKER.search('Issue ' + '4 says')


# One fast test starts a process on purpose: the rclpy-free import needs a fresh interpreter.
# a fresh interpreter that imports modules and runs no node: seconds, in the fast tier
FAST_PROCESS_TESTS = {
    ('test_layout_boundary.py', 'test_ros_free_subpackages_import_without_rclpy'),
    ('test_parameter_table.py', 'test_the_evaluation_builds_the_deployed_policy_without_ros'),
}


def _is_slow_mark(node: ast.expr) -> bool:
    return 'mark.slow' in ast.unparse(node)


def test_every_test_that_starts_a_process_is_in_the_slow_tier():
    """A test naming ``subprocess``/``NodeProcess`` in its body carries ``@pytest.mark.slow``
    (or its module's ``pytestmark`` does), so the fast tier stays in-process."""
    bad, seen = [], 0
    for path in sorted(TESTS.glob('test_*.py')):
        tree = ast.parse(path.read_text())
        module_slow = any(
            isinstance(n, ast.Assign)
            and any(isinstance(t, ast.Name) and t.id == 'pytestmark' for t in n.targets)
            and _is_slow_mark(n.value)
            for n in tree.body
        )
        for fn in tree.body:
            if not (isinstance(fn, ast.FunctionDef) and fn.name.startswith('test_')):
                continue
            names = {
                n.id if isinstance(n, ast.Name) else n.attr
                for n in ast.walk(fn)
                if isinstance(n, ast.Name | ast.Attribute)
            }
            if not names & {'subprocess', 'Popen', 'NodeProcess'}:
                continue
            seen += 1
            slow = module_slow or any(_is_slow_mark(d) for d in fn.decorator_list)
            if not slow and (path.name, fn.name) not in FAST_PROCESS_TESTS:
                bad.append(f'{path.name}::{fn.name}')
    assert seen > 10  # the check sees the process tests (it can fail)
    assert bad == []


def test_neither_core_nor_tools_import_a_node_module():
    """The nodes sit on top: ``core/`` and ``tools/`` never import ``nodes/`` (the evaluation
    builds what the node runs through ``core/controller_params.py``)."""
    bad = [
        f'{path.relative_to(REPO)}:{line} imports {name}'
        for sub in ('core', 'tools')
        for path in modules_of(PKG_SRC / sub)
        for line, name in imported_names(path)
        if name.startswith('ibvs_ilqg_ros.nodes')
    ]
    assert bad == []


def test_the_readme_layout_table_names_every_subpackage_and_module():
    """README's Layout table follows the tree: each subpackage has a row naming its modules."""
    text = (REPO / 'README.md').read_text()
    table = text[text.index('## Layout') :]
    rows = {
        line.split('|')[1].strip().strip('`'): line
        for line in table.splitlines()
        if line.startswith('| `')
    }
    missing = []
    for src in (PKG_SRC, SIM_SRC):
        for sub in sorted(p for p in src.iterdir() if (p / '__init__.py').exists()):
            rel = f'{src.relative_to(REPO)}/{sub.name}/'
            row = rows.get(rel) or next((r for k, r in rows.items() if rel in k), None)
            if row is None:
                missing.append(f'no row for {rel}')
                continue
            for m in sorted(sub.glob('*.py')):
                if m.stem != '__init__' and f'`{m.stem}`' not in row:
                    missing.append(f'{rel}{m.name} not named in its row')
    assert missing == []

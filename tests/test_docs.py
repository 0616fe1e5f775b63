"""The docs describe the software as it is: a short README and no development-history wording."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: phrases that date a fact by the work that produced it
HISTORY = re.compile(
    r"this session|previous session|sessions? ago|throwaway|intermediate version"
    r"|earlier (run|version|session)|we tried|used to (be|mask|sit)",
    re.I,
)


def tracked_files() -> list[Path]:
    names = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    return [ROOT / n for n in names if n != "tests/test_docs.py" and (ROOT / n).is_file()]


def test_readme_is_short():
    assert (ROOT / "README.md").stat().st_size <= 15 * 1024


def test_no_file_tells_the_story_of_the_work():
    hits = []
    for path in tracked_files():
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        hits += [
            f"{path.relative_to(ROOT)}:{i}: {line.strip()}"
            for i, line in enumerate(text.splitlines(), 1)
            if HISTORY.search(line)
        ]
    assert not hits, "\n".join(hits)


def test_the_readme_links_exist():
    readme = (ROOT / "README.md").read_text()
    for link in re.findall(r"\]\(([^)#]+)\)", readme):
        assert (ROOT / link).exists(), link


def test_the_safety_package_depends_on_no_env():
    code = (
        "import sys, safe_marl.safety; "
        "print(sorted(m for m in sys.modules if m.startswith(('safe_marl.envs', 'pettingzoo', "
        "'gymnasium', 'matplotlib'))))"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert loaded == "[]", loaded

"""The docs are reference: README's measured table is what the committed results say, and no committed text
carries a build machine's absolute paths or a numbered run-history label (results are named by what they are:
engine commit, preset, dataset)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO

# an absolute path on a build machine: a home or work folder, or pytest's temporary folders. Not after a word
# character, a dot, $, ~ or another slash, so a relative "out_dir/..." path, "$HOME/x" and URLs do not count
BUILD_PATH = re.compile(r"(?<![\w.$~/-])/(?:work|root|home)/[\w.$-]|/tmp/pytest-of-\w")
# numbered labels of tuning sessions and runs, and of preset versions
RUN_LABELS = [
    re.compile(r"\bsessions? ?\d+", re.IGNORECASE),  # "session" and a number
    re.compile(r"\bs\d{2}-[a-z]", re.IGNORECASE),  # a session's run folder: "s", two digits, "-", a name
    re.compile(r"\bruns? ?\d+\b(?![.,]\d)", re.IGNORECASE),  # "run" and a number (not a figure: "run 34.69")
    re.compile(r"\bV\d{1,2}[a-z]?\b"),  # a preset version: capital V and a number
    re.compile(r"\bv\d{1,2}[a-z]?-[a-z]"),  # a version's run folder: "v", a number, "-", a name
]
SKIP_PARTS = {".venv", "node_modules"}
THIS = Path(__file__).resolve().relative_to(REPO).as_posix()


def committed_text_files() -> list[tuple[str, str]]:
    """(path, text) of every file git tracks that decodes as UTF-8 text (binary files skipped)."""
    names = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    out = []
    for name in names.decode().split("\0"):
        path = REPO / name
        if not name or SKIP_PARTS & set(Path(name).parts) or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue
        try:
            out.append((name, data.decode()))
        except UnicodeDecodeError:
            continue
    return out


def hits(patterns: list[re.Pattern[str]], skip=lambda name: False) -> list[str]:
    found = []
    for name, text in committed_text_files():
        if name == THIS or skip(name):
            continue
        for n, line in enumerate(text.splitlines(), 1):
            for rx in patterns:
                for m in rx.finditer(line):
                    found.append(f"{name}:{n}: {m.group(0)!r} in {line.strip()[:120]}")
    return found


def test_readme_measured_table_is_what_the_committed_results_say():
    r = subprocess.run([sys.executable, "scripts/measured_table.py", "--check", "README.md"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_the_measured_table_check_fails_on_a_changed_figure(tmp_path):
    readme = (REPO / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| lego | gaussians · auto |"))
    changed = tmp_path / "README.md"
    changed.write_text(readme.replace(row, row.replace(" dB |", "1 dB |", 1)))
    r = subprocess.run([sys.executable, "scripts/measured_table.py", "--check", str(changed)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "differs" in r.stderr, r.stderr


def test_no_committed_file_carries_a_build_machine_path():
    # a Dockerfile's paths are the image's, not a build machine's
    found = hits([BUILD_PATH], skip=lambda name: Path(name).name.startswith("Dockerfile"))
    assert not found, "absolute build-machine paths (write them relative to the repository or as " \
                      "$PHOTOFIELD_DATASETS/...):\n" + "\n".join(found)


def test_no_committed_file_carries_a_numbered_run_history_label():
    found = hits(RUN_LABELS)
    assert not found, "run-history labels (name results by engine commit, preset and dataset):\n" + "\n".join(found)


def test_the_label_patterns_catch_labels_and_spare_ordinary_words():
    def labelled(text: str) -> bool:
        return any(rx.search(text) for rx in RUN_LABELS)

    for label in ("in session " "27", "(sessions " "5-22)", "s" "29-base300", "run " "3", "s29-auto-" "run2",
                  "auto " "V8", "v" "7a-ngp_fox"):
        assert labelled(label), label
    for word in ("a session's token", "the first run", "/api/v1/jobs", "uv run pytest", "sha256", "runs/",
                 "ssim 0.98", "s3 bucket", "rerun at 09045db", "a second run 34.69 dB"):
        assert not labelled(word), word
    assert BUILD_PATH.search(" /" "work/main/x") and BUILD_PATH.search('"/' 'root/.cache"')
    assert not BUILD_PATH.search("out_dir/" "work/case") and not BUILD_PATH.search("https://x.org/" "home/a")

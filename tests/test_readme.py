"""The README's library example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_library_example_runs(capsys):
    text = README.read_text()
    section = text.split("## The shield as a library", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert out.startswith("optimal")
    assert "forearm_mid" in out


def test_readme_commands_are_the_ci_commands():
    ci = (README.parent / ".ci" / "run").read_text()
    assert "pip install -e '.[test]'" in README.read_text() and "pip install -q -e '.[test]'" in ci
    assert "python -m pytest" in ci


def _result_files(text: str) -> set[str]:
    """Every profiling/results/... path a text names, with {a,b} alternatives expanded."""
    names = set()
    for ref in re.findall(r"profiling/results/[\w./{},-]+", text):
        ref = ref.rstrip(".,")
        m = re.search(r"\{([^}]*)\}", ref)
        alternatives = [] if m is None else m.group(1).split(",")
        parts = [ref[: m.start()] + alt + ref[m.end() :] for alt in alternatives] if m else [ref]
        for part in parts:
            names |= _result_files(part) if "{" in part else {part}
    return names


def test_every_figure_file_the_docs_name_is_committed():
    root = README.parent
    texts = [README.read_text(), *(p.read_text() for p in (root / "docs").glob("*.md"))]
    named = set().union(*(_result_files(t) for t in texts))
    assert named, "the README cites its figures' files"
    missing = sorted(n for n in named if not (root / n).exists())
    assert missing == []

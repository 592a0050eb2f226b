"""The README and docs: the library example runs, commands parse, every cited file exists."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
SHIELD_DOC = README.parent / "docs" / "shield.md"


def test_the_shield_library_example_runs(capsys):
    text = SHIELD_DOC.read_text()
    section = text.split("## The shield as a library", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert out.startswith("optimal")
    assert "forearm_mid" in out
    shown = re.search(r"It prints\n\n```text\n(.*?)```", section, re.S).group(1)
    assert out == shown  # the output the docs explain is the output it gives


def test_readme_commands_are_the_ci_commands():
    ci = (README.parent / ".ci" / "run").read_text()
    assert "pip install -e '.[test]'" in README.read_text() and "pip install -q -e '.[test]'" in ci
    assert "python -m pytest" in ci
    # the README's command runs first with the test extra only: extras come after it
    first_test = ci.index("python -m pytest")
    for extra in ("pip install -q torch", "lerobot==", ".venv-lerobot/bin/pip"):
        assert ci.index(extra) > first_test, f"{extra} is installed before the first test run"
    assert ci.index("pip install -q -e '.[test]'") < first_test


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


def _commands(text: str) -> list[str]:
    """`edge-runtime ...` and `profile ...` command lines in fenced shell blocks and inline code,
    continuation lines joined; synopses with [optional] or <placeholder> parts are left out."""
    spans = []
    for block in re.findall(r"```(?:bash|sh)\n(.*?)```", text, re.S):
        spans += block.replace("\\\n", " ").splitlines()
    spans += re.findall(r"`((?:edge-runtime|profile) [^`]+)`", text.replace("\n", " "))
    out = []
    for span in spans:
        for part in re.split(r"&&|;|\|", span.split(" #")[0]):
            words = part.split()
            while words and re.fullmatch(r"[A-Z_]+=\S*", words[0]):
                words.pop(0)  # MUJOCO_GL=egl edge-runtime ...
            line = " ".join(words)
            if re.match(r"(edge-runtime|profile)( |$)", line) and not re.search(r"[\[<]|\.\.\.", line):
                out.append(line)
    return out


def _parser(words: list[str]):
    from edge_runtime.app import cli, runner
    from profiling import evaluate, profile

    if words[0] == "profile":
        return profile.build_parser(), words[1:]
    if words[1:2] == ["run"]:
        return runner.build_parser(), words[2:]
    if words[1:2] == ["evaluate"]:
        return evaluate.build_parser(), words[2:]
    if words[1:2] == ["profile"]:
        return profile.build_parser(), words[2:]
    return cli.build_parser(), words[1:]


def _bad_commands(texts: list[str]) -> tuple[int, list[str]]:
    """How many commands the texts hold, and those their parser rejects (with its message)."""
    import contextlib
    import io
    import shlex

    commands = [c for t in texts for c in _commands(t)]
    bad = []
    for command in commands:
        parser, args = _parser(shlex.split(command))
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                parser.parse_args(args)
        except SystemExit as exc:
            if exc.code != 0:
                bad.append(f"{command}: {err.getvalue().strip().splitlines()[-1]}")
    return len(commands), bad


def test_every_command_in_the_readme_and_docs_parses():
    root = README.parent
    texts = [README.read_text(), *(p.read_text() for p in sorted((root / "docs").glob("*.md")))]
    n, bad = _bad_commands(texts)
    assert n >= 20 and bad == []


def test_a_command_with_a_flag_that_does_not_exist_is_caught():
    text = "Run `edge-runtime evaluate --episodes 4`, then:\n```bash\nedge-runtime run --no-such-flag\n```\n"
    n, bad = _bad_commands([text])
    assert n == 2 and len(bad) == 1 and "--no-such-flag" in bad[0]

"""What the commands print: progress on stderr (lines without a terminal, a bar with one), the
summary, `--version`, `list`, `eval` and `render`, and the README's examples as written.

One README run (its own `evoac train ... --out runs/a2c`, in-process, in a temporary working
directory) serves most tests; stderr is a `StringIO` there, so progress comes as lines.
"""

import contextlib
import importlib.metadata
import io
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

import evoac
from evoac import cli
from evoac.envs.specs import ENV_SPECS
from evoac.interop import RENDER_EXTRA

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"


def doc_pages() -> list[Path]:
    """The README, then the docs site's pages in the order of its nav (mkdocs.yml)."""
    nav = re.findall(r":\s*(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), flags=re.M)
    return [README, *(ROOT / "docs" / page for page in nav)]


def readme_section(title: str) -> str:
    """The section `## title` of the README or of the docs page that holds it."""
    for page in doc_pages():
        text = page.read_text()
        start = text.find(f"\n## {title}\n")
        if start >= 0:
            end = text.find("\n## ", start + 1)
            return text[start : end if end > 0 else None]
    raise AssertionError(f"no section {title!r} in the README or the docs")


def code_blocks(section: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", section, flags=re.S)


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """`evoac ARGV` in this process: (exit code, stdout, stderr), stderr not a terminal."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            cli.main(argv)
        except SystemExit as exit_info:
            code = exit_info.code
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    """The README's training command, run as written where its Python examples run."""
    (command,) = [
        line
        for block in code_blocks(readme_section("Trained policies in plain Gymnasium"), "bash")
        for line in block.splitlines()
        if line.startswith("evoac train")
    ]
    cwd = tmp_path_factory.mktemp("readme")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(cwd)
        patch.setenv("TTY_COMPATIBLE", "0")  # whatever runs the tests: no terminal here
        code, stdout, stderr = run_cli(shlex.split(command)[1:])
    assert code == 0, stderr
    return cwd, stdout, stderr


def test_version_prints_the_package_version(capsys):
    cli.main(["--version"])
    assert capsys.readouterr().out == f"evoac {evoac.__version__}\n"
    assert evoac.__version__ == importlib.metadata.version("evoac")


def test_evoac_alone_prints_its_help_with_the_version_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([])
    assert exit_info.value.code == 0
    printed = capsys.readouterr().out
    assert printed.startswith("Usage: ") and "--version" in printed and "train" in printed


def test_progress_without_a_terminal_is_plain_lines_on_stderr_compiling_first(readme_run):
    _, stdout, stderr = readme_run
    lines = stderr.splitlines()
    assert lines[0] == "a2c CartPole-v0: compiling (4 seeds x 500 training episodes)"
    assert re.fullmatch(r"a2c CartPole-v0: training \(compiling took \d+\.\d s\)", lines[1])
    progress = [re.match(r"a2c CartPole-v0: +(\d+)% · (\S+) elapsed, ETA (\S+) · it ", line)
                for line in lines[2:]]  # fmt: skip
    assert progress and all(progress), lines
    percents = [int(m[1]) for m in progress]
    assert percents == sorted(percents) and percents[-1] == 100
    assert all(re.fullmatch(r"\d+:\d\d:\d\d", m[2]) and re.fullmatch(r"\d+:\d\d:\d\d", m[3])
               for m in progress)  # fmt: skip
    # The clock counts compile time: the first line after compiling shows at least that much.
    compile_s = float(re.search(r"took (\d+\.\d)", lines[1])[1])
    h, m, s = map(int, progress[0][2].split(":"))
    assert h * 3600 + m * 60 + s >= round(compile_s) - 1
    assert "\r" not in stderr and "compiling (" not in stdout and "ETA" not in stdout


def test_progress_on_a_terminal_is_a_bar_on_stderr_with_a_compiling_phase_and_an_eta(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # rich: stderr is a terminal, 200 columns wide
    monkeypatch.setenv("COLUMNS", "200")
    argv = ["train", "a2c", "--seeds", "2", "--max-episodes", "40", "--eval-every", "20"]
    code, stdout, stderr = run_cli([*argv, "--out", str(tmp_path / "run")])
    assert code == 0, stderr
    frames = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", stderr).replace("\r", "\n")
    assert re.search(r"a2c CartPole-v0 .*\d:\d\d:\d\d ETA - compiling \.\.\.", frames)
    assert re.search(r"ETA \d:\d\d:\d\d it \d+ · eps", frames)
    assert "━" not in stdout and "compiling ..." not in stdout


def test_summary_says_how_many_seeds_got_there_and_gives_both_rates(readme_run):
    cwd, stdout, _ = readme_run
    summary = json.loads((cwd / "runs/a2c/summary.json").read_text())
    first, rates, where = stdout.splitlines()
    hits = summary["aggregate"]["first_hit_episodes"]
    assert f"first hit: {hits['n']} of 4 seeds, mean {hits['mean']:.1f} training episodes " \
           "[95% CI " in first  # fmt: skip
    match = re.fullmatch(
        r"(\d+\.\d) s wall, (\d+\.\d) s of it compiling; ([\d,]+) training env steps over all "
        r"4 seeds: ([\d.,]+)(k|M)? steps/s steady \(compile excluded\), ([\d.,]+)(k|M)? steps/s "
        r"over the whole wall time",
        rates,
    )
    assert match, rates
    steps = summary["train_steps_total"]
    assert int(match[3].replace(",", "")) == steps
    scale = {"k": 1e3, "M": 1e6, None: 1}
    wall, compile_s = summary["wall_time_s"], summary["compile_time_s"]
    steady, whole = (float(match[i].replace(",", "")) * scale[match[i + 1]] for i in (4, 6))
    assert steady == pytest.approx(steps / (wall - compile_s), 0.01)
    assert whole == pytest.approx(steps / wall, 0.01)
    assert where == "results: runs/a2c"


def test_summary_of_a_run_where_no_seed_got_there_says_none_within_the_budget(tmp_path):
    argv = ["train", "a2c", "--seeds", "2", "--max-episodes", "10", "--quiet"]
    code, stdout, stderr = run_cli([*argv, "--out", str(tmp_path / "run")])
    assert code == 0 and stderr == ""
    assert stdout.splitlines()[0] == (
        "a2c on CartPole-v0, 2 seeds: first hit: none of 2 seeds within the budget; "
        "solved: none of 2 seeds within the budget"
    )


RUN_BLOCKS = """
import json, sys, traceback
namespace = {"__name__": "__main__"}
for line, code in json.loads(sys.stdin.read()):
    try:
        exec(compile(code, f"README.md, block at line {line}", "exec"), namespace)
    except BaseException:
        traceback.print_exc()
        sys.exit(f"the README's python block at line {line} failed")
"""


def python_blocks(text: str) -> list[tuple[int, str]]:
    """`(line, code)` of every ```python block, the line of its opening fence 1-based."""
    return [
        (text.count("\n", 0, match.start()) + 1, match.group(1))
        for match in re.finditer(r"^```python\n(.*?)^```$", text, re.MULTILINE | re.DOTALL)
    ]


def test_python_blocks_are_found():
    blocks = python_blocks("text\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb\n```\n")
    assert blocks == [(2, "a = 1\n"), (8, "b\n")]


def test_every_python_block_of_the_readme_runs_as_written(readme_run):
    """In order, in one namespace (as a notebook's cells), in a fresh process, where the
    README's training command ran."""
    cwd, _, _ = readme_run
    blocks = [block for page in doc_pages() for block in python_blocks(page.read_text())]
    assert any("evoac.train(" in code for _, code in blocks)
    assert any("evoac.load_policy(" in code for _, code in blocks)
    src = str(Path(evoac.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-c", RUN_BLOCKS],
        input=json.dumps(blocks),
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]


def test_eval_prints_min_and_max_not_brackets(readme_run):
    cwd, _, _ = readme_run
    code, stdout, stderr = run_cli(["eval", str(cwd / "runs/a2c"), "--episodes", "3"])
    assert code == 0, stderr
    seed_lines = [line for line in stdout.splitlines() if line.startswith("  seed")]
    assert len(seed_lines) == 4
    for line in seed_lines:
        assert re.match(r"  seed +\d+: mean +-?[\d.]+, min -?[\d.]+, max -?[\d.]+", line), line
        assert "[" not in line


def test_render_reports_the_frames_the_gif_holds(readme_run):
    pytest.importorskip("pygame")
    image = pytest.importorskip("PIL.Image")
    cwd, _, _ = readme_run
    (command,) = [
        line.split("&& ", 1)[1]
        for block in code_blocks(readme_section("Trained policies in plain Gymnasium"), "bash")
        for line in block.splitlines()
        if "evoac render" in line
    ]
    argv = shlex.split(command)[1:]
    argv[argv.index("runs/a2c")] = str(cwd / "runs/a2c")
    argv[argv.index("--out") + 1] = str(cwd / "cartpole.gif")
    code, stdout, stderr = run_cli(argv)
    assert code == 0, stderr
    written = int(re.search(r"(\d+) frames written", stdout)[1])
    with image.open(cwd / "cartpole.gif") as gif:
        assert gif.n_frames == written


def test_render_install_hint_matches_the_readme():
    section = readme_section("Trained policies in plain Gymnasium")
    assert (
        "pip install 'evoac[render]'" in RENDER_EXTRA and "pip install 'evoac[render]'" in section
    )
    assert "pip install -e '.[render]'" in RENDER_EXTRA and "pip install -e '.[render]'" in section


def test_list_aligns_every_column_and_the_readme_names_every_environment(capsys):
    cli.main(["list"])
    sections = re.split(r"^(?=\S)", capsys.readouterr().out, flags=re.M)
    for section in filter(None, sections):
        rows = section.splitlines()[1:]
        starts = {re.match(r"  \S.*?\S {2,}(?=\S)", row).end() for row in rows}
        assert len(starts) == 1, section
    overview = readme_section("CLI overview")
    assert [env_id for env_id in ENV_SPECS if f"`{env_id}`" not in overview] == []

"""Every command the README and sweeps/README.md print works when pasted into bash as printed.

Each `python -m navllm...` line of their code blocks runs through `bash -c` in its check form,
which parses and composes exactly what the full command would, without the hours of work:
`navllm.run` and `navllm.report` with Hydra's `--cfg job` (a sweep's `-m` with `--cfg hydra`,
where the sweeper's params live), `navllm.ablate` with `ablate.dry_run=true` (every job's config
composed and checked), a benchmark with `--help`."""
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = ("README.md", "sweeps/README.md")


def code_lines(text: str) -> list[str]:
    """Lines of fenced ```bash blocks and of indented (4-space) code blocks."""
    lines, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = line.strip() in ("```bash", "```sh")
            continue
        if fenced or line.startswith("    "):
            lines.append(line.strip())
    return lines


def documented_commands() -> list[tuple[str, str]]:
    found = []
    for doc in DOCS:
        for line in code_lines((REPO / doc).read_text()):
            if line.startswith("python -m navllm."):
                command = re.sub(r"\s+#\s.*$", "", line)  # drop the trailing comment
                found.append((doc, command))
    return found


def check_form(command: str) -> str:
    words = shlex.split(command)
    module = words[2]
    if module == "navllm.ablate":
        return command + " ablate.dry_run=true"
    if module.startswith("navllm.bench"):
        return command + " --help"
    head, rest = command.split(module, 1)
    if re.search(r"(^|\s)(-m|--multirun)(\s|$)", rest):  # --cfg and -m exclude each other
        return head + module + re.sub(r"(^|\s)(-m|--multirun)(?=\s|$)", "", rest, count=1) + " --cfg hydra"
    return command + " --cfg job"


def test_the_docs_print_commands():
    modules = {shlex.split(c)[2] for _, c in documented_commands()}
    assert {"navllm.run", "navllm.ablate", "navllm.report", "navllm.bench"} <= modules


@pytest.mark.parametrize("doc,command", documented_commands(), ids=lambda x: x if "/" in x else None)
def test_documented_command_works_in_bash(doc, command, tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "PYTHONPATH": str(REPO)}
    proc = subprocess.run(["bash", "-c", check_form(command)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{doc}: `{command}` failed in bash:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    if "hydra.sweeper.params" in command:  # the narrowed range reached the sweeper intact
        assert "float(0.2, 0.9)" in proc.stdout

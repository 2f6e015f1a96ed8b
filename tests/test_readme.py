"""Every command in README.md runs: the test extracts the `python ...` lines of its code blocks and runs
them in order, with outputs redirected to a temporary folder and tiny budgets appended (later flags
override earlier ones), so the README cannot rot. `make` lines are what CI itself runs; `torchrun` is
covered by the DDP test in test_train.py."""
import os
import re
import shlex
import subprocess
import sys

from conftest import ROOT

TINY = {  # what each command gets appended: seconds instead of minutes, same code paths
    "00_world.py": ["--episodes", "1"],
    "03_policy.py": ["--latency-calls", "5"],
    "04_train.py": ["--demos", "1", "--steps", "2", "--log-every", "1"],
    "05_rollout.py": ["--episodes", "1"],
    "tools/train_ab.py": ["--rounds", "1", "--steps", "1", "--batch", "4"],
}


def readme_commands():
    text = open(os.path.join(ROOT, "README.md")).read()
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    return [line.strip() for block in blocks for line in block.splitlines() if line.strip().startswith("python ")]


def test_readme_has_the_quickstart_and_commands():
    text = open(os.path.join(ROOT, "README.md")).read()
    assert "make demo" in text and "make test" in text
    assert len(readme_commands()) >= 8


def test_every_readme_command_runs(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1", MPLBACKEND="Agg")
    for line in readme_commands():
        args = shlex.split(line)[1:]
        args = [a.replace("runs/", f"{tmp_path}/runs/").replace("data/demos", f"{tmp_path}/demos") for a in args]
        args = [ROOT if a == "../vp-vla-before" else a for a in args]  # the A/B's other checkout: this one
        extra = list(TINY.get(args[0], []))
        if args[0] == "04_train.py":
            extra += ["--demos-dir", f"{tmp_path}/demos"]
        proc = subprocess.run([sys.executable, *args, *extra], cwd=ROOT, env=env, capture_output=True,
                              text=True, timeout=600)
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-2000:]}"

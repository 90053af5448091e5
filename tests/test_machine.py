"""What a figure was measured on (`retovla.machine`): the CPU's float-relevant flags, the stack, the commit."""

import subprocess

from retovla import machine


def test_describe_names_the_cpu_flags_the_stack_and_the_commit():
    line = machine.describe()
    assert f"{machine.cpu()['cores']} cores (" in line
    assert all(f"{package} {version}" in line for package, version in machine.stack().items())
    assert "torch" in machine.stack() and line.endswith(f"retovla commit {machine.commit()}")


def test_commit_is_the_checkouts_head_and_says_when_tracked_files_changed(tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    head = subprocess.run(
        ["git", "-C", str(tmp_path), "rev-parse", "--short=7", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    assert machine.commit(tmp_path) == head
    (tmp_path / "untracked.txt").write_text("not code")
    assert machine.commit(tmp_path) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert machine.commit(tmp_path) == head + "+changes"


def test_commit_outside_a_checkout_falls_back_to_the_installed_version(tmp_path):
    assert machine.commit(tmp_path).startswith(("version ", "unknown"))

"""provenance: the commit (with its override and dirty mark), the code fingerprint and the host
CPU that runs record."""

import subprocess

from phinav_jax import provenance


def test_host_cpu_reads_the_model_name_and_falls_back(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14\n"
                    "processor\t: 1\nmodel name\t: AMD EPYC 9R14\n")
    assert provenance.host_cpu(info) == "AMD EPYC 9R14"
    info.write_text("processor\t: 0\nmodel name\t:\n")  # an empty name is no name
    assert provenance.host_cpu(info) not in ("", "AMD EPYC 9R14")
    assert provenance.host_cpu(tmp_path / "missing") not in ("",)
    rec = provenance.host()
    assert set(rec) == {"host_cpu", "cpu_count"} and rec["cpu_count"] >= 1 and rec["host_cpu"]


def test_commit_override_dirty_mark_and_outside_git(tmp_path, monkeypatch):
    monkeypatch.delenv("PHINAV_COMMIT", raising=False)
    assert provenance.commit(root=tmp_path) == "unknown"
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(tmp_path)]
    subprocess.run(git + ["init", "-q"], check=True)
    (tmp_path / "a.txt").write_text("1")
    subprocess.run(git + ["add", "a.txt"], check=True)
    subprocess.run(git + ["commit", "-qm", "a"], check=True)
    head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], check=True,
                          capture_output=True, text=True).stdout.strip()
    assert provenance.commit(root=tmp_path) == head
    assert provenance.commit(dirty=True, root=tmp_path) == head
    (tmp_path / "a.txt").write_text("2")
    assert provenance.commit(root=tmp_path) == head
    assert provenance.commit(dirty=True, root=tmp_path) == head + "+dirty"
    monkeypatch.setenv("PHINAV_COMMIT", "abc1234")
    assert provenance.commit(dirty=True, root=tmp_path) == "abc1234"


def test_code_version_follows_the_code_not_the_docs(tmp_path):
    for rel, text in (("phinav_jax/a.py", "x = 1\n"), ("phinav_jax/sub/b.py", "y = 2\n"),
                      ("experiments/c.py", "z = 3\n"), ("pyproject.toml", "[project]\n"),
                      ("README.md", "read me\n"), ("docs/results/r.md", "results\n")):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    v = provenance.code_version(tmp_path)
    assert len(v) == 16 and v == provenance.code_version(tmp_path)
    (tmp_path / "README.md").write_text("changed\n")
    (tmp_path / "docs/results/r.md").write_text("more results\n")
    (tmp_path / "phinav_jax/notes.txt").write_text("not code\n")
    assert provenance.code_version(tmp_path) == v
    for rel in ("phinav_jax/sub/b.py", "experiments/c.py", "pyproject.toml"):
        old = (tmp_path / rel).read_text()
        (tmp_path / rel).write_text(old + "# changed\n")
        assert provenance.code_version(tmp_path) != v, rel
        (tmp_path / rel).write_text(old)
    assert provenance.code_version(tmp_path) == v
    # a file left out (the suite's runner) does not count
    left_out = provenance.code_version(tmp_path, exclude=("experiments/c.py",))
    assert left_out != v
    (tmp_path / "experiments/c.py").write_text("z = 4\n")
    assert provenance.code_version(tmp_path, exclude=("experiments/c.py",)) == left_out
    assert provenance.code_version(tmp_path) != v
    (tmp_path / "experiments/c.py").write_text("z = 3\n")
    (tmp_path / "experiments/c.py").rename(tmp_path / "experiments/d.py")  # a rename counts
    assert provenance.code_version(tmp_path) != v

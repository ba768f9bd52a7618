"""The README's Python API example runs as it is written."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_python_example_runs(tmp_path, monkeypatch, capsys):
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Python API"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)   # its campaign writes logs/api-run here
    exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("converged (50, 2)") and float(out[0].split()[-1]) <= 0
    assert out[1].split()[0] == "ok" and int(out[1].split()[1]) > 1
    assert out[2].split()[0] in ("holds", "violated", "inconclusive")
    assert (tmp_path / "logs" / "api-run" / "campaign.sqlite").is_file()

"""Write pyproject.toml's mypy baseline: for each module of harvestcli/core that mypy finds errors in now, the error
codes it finds there are switched off for that module (and only there), so `mypy` in .ci/run passes and every
module stays checked for every other kind of error; new modules get every check. Rerun after fixes shrinks it;
deleting a module's entry by hand and fixing what mypy then says is the intended way forward.
Usage: python3 scripts/mypy_baseline.py [repo root, default: this checkout]"""
import collections
import re
import subprocess
import sys
from pathlib import Path

BEGIN = "# mypy baseline: begin"
END = "# mypy baseline: end"
root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]
pp = root / "pyproject.toml"
text = pp.read_text()
if BEGIN in text:  # measure without the old baseline
    text = text[: text.index(BEGIN)].rstrip() + "\n" + text[text.index(END) + len(END):].lstrip("\n")
    pp.write_text(text)
out = subprocess.run([sys.executable, "-m", "mypy", "--no-pretty", "--hide-error-context"], cwd=root,
                     capture_output=True, text=True).stdout
codes = collections.defaultdict(set)
pat = re.compile(r"^(harvestcli/\S+?\.py):\d+(?::\d+)?: error: .*\[([a-z-]+)\]$")
for line in out.splitlines():
    m = pat.match(line)
    if m:
        mod = m[1][:-3].replace("/", ".").removesuffix(".__init__")
        codes[mod].add(m[2])
    elif ": error:" in line:
        sys.exit(f"an error without a code (fix it first): {line}")
groups = collections.defaultdict(list)
for mod, cs in codes.items():
    groups[tuple(sorted(cs))].append(mod)
block = [BEGIN + f" (written by scripts/mypy_baseline.py: {sum(len(v) for v in groups.values())} modules; "
         "delete a module from it once mypy is clean there)"]
for cs, mods in sorted(groups.items(), key=lambda kv: (len(kv[0]), kv[0])):
    block += ["[[tool.mypy.overrides]]", "module = ["]
    line = "   "
    for m in sorted(mods):
        if len(line) + len(m) + 4 > 118:
            block.append(line)
            line = "   "
        line += f' "{m}",'
    block += [line, "]", "disable_error_code = [" + ", ".join(f'"{c}"' for c in cs) + "]", ""]
block[-1] = END
pp.write_text(text.rstrip() + "\n\n" + "\n".join(block) + "\n")
n_err = sum(1 for line in out.splitlines() if ": error:" in line)
print(f"baseline: {n_err} errors in {len(codes)} modules; codes:",
      dict(collections.Counter(c for cs in codes.values() for c in cs)))
check = subprocess.run([sys.executable, "-m", "mypy"], cwd=root, capture_output=True, text=True)
print("mypy now:", check.stdout.strip().splitlines()[-1] if check.stdout.strip() else check.stderr.strip())
sys.exit(check.returncode)

"""Print pyproject's requirements for an image: the base dependencies and the named extras' own
(``--extra ground``), so an image's dependency layer is built before its sources are copied and
the pins live in pyproject.toml alone."""

import argparse
import tomllib

p = argparse.ArgumentParser(description=__doc__)
p.add_argument("--extra", action="append", default=[], help="an extra of pyproject.toml")
args = p.parse_args()
with open("pyproject.toml", "rb") as f:
    project = tomllib.load(f)["project"]
extras = project["optional-dependencies"]
deps = list(project["dependencies"])
for name in args.extra:
    if name not in extras:
        raise SystemExit(f"requirements: no extra {name!r} in pyproject.toml ({', '.join(extras)})")
    deps += [d for d in extras[name] if not d.startswith("flyinghand")]  # the self-references
print("\n".join(dict.fromkeys(deps)))

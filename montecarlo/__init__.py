"""The validation framework: closed-loop Monte Carlo campaigns of the planner, their statistics,
recordings and reports.  Subpackages by job (see README "Layout"): `loop`, `runs`, `results`,
`recording`, `reporting`, and `cli` on top; `errors`, `records`, `names`, `files` and `warmup` at
the bottom."""
import importlib.metadata


def package_version():
    """The installed ``cilqg`` distribution's version (stored with every campaign; ``cilqg --version``)."""
    try:
        return importlib.metadata.version("cilqg")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"

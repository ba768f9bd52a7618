"""How the command line counts things in its sentences ("1 episode", "2 episodes") and prints a
constraint's margin, whose sign says whether it holds."""

__all__ = ["counted", "signed"]


def counted(n, noun, plural=None):
    """``"<n> <noun>"`` with the noun in the plural unless ``n`` is 1 (``plural``: an irregular one;
    default ``noun + "s"``); ``n`` is printed as given (an int, or a string already formatted)."""
    one = str(n).replace(",", "") in ("1", "1.0")
    return f"{n} {noun if one else plural or noun + 's'}"


def signed(value, decimals=4):
    """``value`` with its sign to ``decimals`` decimals; one too small for them in scientific notation
    (``-5.6e-06``, not ``+0.0000`` or ``-0.0000``: a margin's sign says whether its constraint holds);
    exactly 0 as ``+0.0000``; ``None`` or NaN as ``-``."""
    if value is None or value != value:
        return "-"
    if value != 0.0 and abs(value) < 0.5 * 10.0 ** -decimals:
        return f"{value:+.1e}"
    return f"{value:+.{decimals}f}"

"""How the command line counts things in its sentences: "1 episode", "2 episodes"."""

__all__ = ["counted"]


def counted(n, noun, plural=None):
    """``"<n> <noun>"`` with the noun in the plural unless ``n`` is 1 (``plural``: an irregular one;
    default ``noun + "s"``); ``n`` is printed as given (an int, or a string already formatted)."""
    one = str(n).replace(",", "") in ("1", "1.0")
    return f"{n} {noun if one else plural or noun + 's'}"

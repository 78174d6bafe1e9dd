"""Exceptions and warnings stomax raises.  Each message names the bad value and the fix."""
import difflib


class StomaxError(Exception):
    """Base class of every stomax error."""


class SamplerValueError(StomaxError, ValueError):
    """A sampler parameter, schedule value or time grid is out of range."""


class UnknownSamplerError(StomaxError, KeyError):
    """No loaded plugin provides a sampler of that name."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class AdapterError(StomaxError):
    """No adapter claims a target, or an adapter cannot patch it."""


class PatchError(StomaxError):
    """Patching or unpatching an upstream checkout failed; the checkout is left untouched."""


class NonFiniteError(StomaxError, FloatingPointError):
    """A network output or sample is NaN or infinite."""


class StomaxWarning(UserWarning):
    """A legal but questionable choice (e.g. StoMax with the posterior variance)."""


class OutputError(StomaxError, OSError):
    """A file or folder stomax must write cannot be written (read-only, full disk, missing
    folder); the message names the path and the fix, and nothing half-written is left."""


class InputFileError(StomaxError, ValueError):
    """An input file (molecules, reference SMILES, plugin) cannot be used as given; the message
    names the file and what is wrong with it."""


class MissingInputError(InputFileError, FileNotFoundError):
    """An input file or folder the user named does not exist."""


class InputValueError(StomaxError, ValueError):
    """A value passed to stomax (an array's shape or dtype, a dataset, protocol or split name,
    an option) is not one it accepts; the message names the value and what is accepted."""


class NotSupportedError(AdapterError, NotImplementedError):
    """An adapter does not implement what was asked of it (loading for `stomax bench`,
    sampling, a hook)."""


def did_you_mean(names, accepted) -> str:
    """`` (did you mean 'temperature'?)`` for misspelt parameter names, else ``""``."""
    accepted = list(accepted)
    hits = [m[0] for n in names for m in [difflib.get_close_matches(n, accepted, n=1)] if m]
    return f" (did you mean {', '.join(repr(h) for h in dict.fromkeys(hits))}?)" if hits else ""

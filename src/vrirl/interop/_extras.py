"""The former home of ``require``; it now lives in ``vrirl.extras``."""

from vrirl.extras import EXTRAS, require

__all__ = ["EXTRAS", "require"]

"""fatjax's own tunable controllers, by class name, and what each can tune (the CLI's
`fatjax tune --help` lists them). A controller of any class that declares a `tunables`
table can be tuned; nothing needs registering here for `tune` to accept it."""

from __future__ import annotations

from ..baselines import PolarUnicycle, ProjectedFeedback, SamsonChained
from ..controller import FATController

TUNABLE = {
    cls.__name__: tuple(cls.tunables) for cls in (FATController, ProjectedFeedback, PolarUnicycle, SamsonChained)
}

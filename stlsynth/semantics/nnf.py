"""The negation normal form lives in the spec layer (:mod:`stlsynth.spec.nnf`), so the
checker can say how far a formula looks with the same function the semantics use. This
name is the same module object (not a copy): ``stlsynth.semantics.nnf is
stlsynth.spec.nnf``."""

import sys

from stlsynth.spec import nnf as _nnf

sys.modules[__name__] = _nnf

"""Import and export of flat Dec-POMDPs in the MADP Toolbox ``.dpomdp`` format.

* :func:`read_dpomdp` parses a file (``.gz`` too) into a :class:`FlatModel` (dense tensors);
* :func:`write_dpomdp` writes a :class:`FlatModel` back as ``.dpomdp`` text;
* :func:`flat_to_model` (:func:`dpomdp_to_model` straight from a file) turns a
  :class:`FlatModel` into a :class:`~macdec_dsl.model.CompiledModel` whose options are the
  primitive actions (a MacDec-POMDP with one-step options is the Dec-POMDP itself).
"""

from .flat import FlatModel
from .read import load_dpomdp_text, parse_dpomdp, read_dpomdp
from .to_model import dpomdp_to_model, flat_to_model
from .write import write_dpomdp

__all__ = [
    "FlatModel",
    "dpomdp_to_model",
    "flat_to_model",
    "load_dpomdp_text",
    "parse_dpomdp",
    "read_dpomdp",
    "write_dpomdp",
]

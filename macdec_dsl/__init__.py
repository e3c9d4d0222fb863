"""macdec: a declarative language and compiler for MacDec-POMDP planning of robot teams."""

__version__ = "0.1.0"

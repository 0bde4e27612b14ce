"""ACE-D (multi-agent adaptive co-evolution in dynamic environments) as TorchRL components."""

__version__ = "0.1.0.dev0"

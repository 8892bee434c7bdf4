"""Policies: MLP controllers and their export."""
from quadtorch.policies.mlp import ExportedPolicy, MLPPolicy, export_policy, mlp

__all__ = ["ExportedPolicy", "MLPPolicy", "export_policy", "mlp"]

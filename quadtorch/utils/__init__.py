"""Small math helpers shared by the dynamics, sensors and tasks."""
from quadtorch.utils.rotations import cross, euler_zyx_to_matrix, exp_so3, matvec, mat_t_vec, matmul3, skew

__all__ = ["cross", "euler_zyx_to_matrix", "exp_so3", "matvec", "mat_t_vec", "matmul3", "skew"]

"""The method of lines: grids, upwind schemes, the generator A(u) of the discretised dynamics, and its kernels."""

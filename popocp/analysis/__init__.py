"""What proves a result: the minimum-principle checker, the Monte Carlo robots, method comparison, grid convergence."""

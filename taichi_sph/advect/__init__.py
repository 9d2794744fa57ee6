"""ALE advection (paper §3): velocity fields, tableaux, the right-hand side, steppers (explicit RK, RKC), the step
controller, the blow-up monitor and the run (:class:`taichi_sph.advect.advection.Advection`)."""

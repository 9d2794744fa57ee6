"""ALE advection (paper §3): velocity fields, Runge-Kutta tableaux and the advection of a cloud."""

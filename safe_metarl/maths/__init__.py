"""Maths below the systems: the Differential Algebra (`da`) and the input sets (`sets`)."""

"""FMI 2.0 co-simulation: export the project's plants as FMUs, step any FMU as a plant."""

"""The flight software: estimation, the linear MPCs and the NMPC, references, modes, MAVLink links."""

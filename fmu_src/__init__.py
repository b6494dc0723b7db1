"""The plant FMU's sources: C99 core and FMI layers, and the one variable table they are built from."""

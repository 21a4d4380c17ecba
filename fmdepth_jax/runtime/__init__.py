"""How the library runs: compiler options, devices, errors, the command line, files and logs."""

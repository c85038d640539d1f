"""Grid commands (run, status, resume, export, db): see the grid issue."""

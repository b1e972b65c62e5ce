"""File I/O helpers shared by every stage."""

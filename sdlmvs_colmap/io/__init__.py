"""Readers and writers for the file formats the project meets."""

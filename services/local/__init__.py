"""Composition roots: the command line, the embedded demo and the process harness.

Modules here may import every service and ``shared``; no service imports them.
"""

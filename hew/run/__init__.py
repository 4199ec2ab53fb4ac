"""Runs: run folders and their outputs (``outputs``), typed settings from files
(``settings``), and the offline demo (``demo``).
"""

"""Profiles (smoke, local, paper) shipped as package data."""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent
PROFILES = tuple(sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))

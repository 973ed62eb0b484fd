"""Shared truth about vehicles: profiles (TOML -> frozen dataclasses), frames and control allocation."""

from .loader import ProfileError, list_profiles, load_profile
from .schema import Profile

__all__ = ["Profile", "ProfileError", "list_profiles", "load_profile"]

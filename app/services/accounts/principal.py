"""Who a request is: a user (by login session or personal API token) or the admin token."""

from __future__ import annotations

from dataclasses import dataclass, replace

ADMIN = "admin"
EXPERIMENTER = "experimenter"
VIEWER = "viewer"
ROLES = (ADMIN, EXPERIMENTER, VIEWER)
"""admin: users, every study, settings; experimenter: creates studies and manages those
they own or are a member of; viewer: reads the counts and analysis of their studies."""

BREAK_GLASS_NAME = "admin token"
"""How the audit trail names a request made with ``PROTOCOMM_ADMIN_TOKEN``."""


@dataclass(frozen=True)
class Principal:
    user_id: int | None
    """None: the admin token (the break-glass admin, as before accounts)."""
    name: str
    role: str
    address: str = ""
    """The client's address, for the audit trail."""

    @property
    def is_admin(self) -> bool:
        return self.role == ADMIN

    @property
    def writes(self) -> bool:
        """Whether the role may change anything (every role but viewer)."""
        return self.role != VIEWER

    def at(self, address: str) -> Principal:
        return replace(self, address=address)


BREAK_GLASS = Principal(None, BREAK_GLASS_NAME, ADMIN)
COMMAND_LINE = Principal(None, "command line", ADMIN)
"""Who the audit trail says made a change with ``protocomm users``."""

"""Experimenter accounts (issue 34): users and their roles, server-side sessions, personal
API tokens, study owners and members, and the append-only audit trail.

Who a request is is a :class:`~app.services.accounts.principal.Principal`; what it may see
and do with a study is decided in one place, :mod:`app.services.accounts.membership`.
"""

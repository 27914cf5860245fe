"""accounts kept whole by the database: user names unique whatever their case, and the
audit trail append-only (triggers refuse to change or delete a line)

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-23 02:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None

REFUSAL = "the audit trail is append-only: its lines are never changed or deleted"

_PG_FUNCTION = f"""
CREATE FUNCTION audit_log_append_only() RETURNS trigger AS $$
BEGIN
    RAISE EXCEPTION '{REFUSAL}';
END
$$ LANGUAGE plpgsql
"""


def upgrade() -> None:
    _refuse_names_differing_in_case()
    op.create_index("uq_users_name_lower", "users", [sa.text("lower(name)")], unique=True)
    if op.get_bind().dialect.name == "postgresql":
        op.execute(_PG_FUNCTION)
        op.execute(
            "CREATE TRIGGER audit_log_append_only BEFORE UPDATE OR DELETE ON audit_log "
            "FOR EACH ROW EXECUTE FUNCTION audit_log_append_only()"
        )
    else:
        for event in ("UPDATE", "DELETE"):
            op.execute(
                f"CREATE TRIGGER audit_log_no_{event.lower()} BEFORE {event} ON audit_log "
                f"BEGIN SELECT RAISE(ABORT, '{REFUSAL}'); END"
            )


def _refuse_names_differing_in_case() -> None:
    """Users made before could (two created at the same moment) have names that differ only
    in case: say which, rather than fail on the index."""
    clashes = (
        op.get_bind()
        .execute(sa.text("SELECT lower(name) FROM users GROUP BY lower(name) HAVING count(*) > 1"))
        .scalars()
        .all()
    )
    if clashes:
        raise RuntimeError(
            f"user names that differ only in case: {', '.join(sorted(clashes))}; rename one "
            "of each in the users table before this upgrade"
        )


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER audit_log_append_only ON audit_log")
        op.execute("DROP FUNCTION audit_log_append_only()")
    else:
        op.execute("DROP TRIGGER audit_log_no_update")
        op.execute("DROP TRIGGER audit_log_no_delete")
    op.drop_index("uq_users_name_lower", table_name="users")

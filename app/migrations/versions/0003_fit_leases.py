"""fits: leases (owner, attempt, lease_until, leases_lost) for several replicas on one job table.

A running fit belongs to the replica named in ``owner`` until ``lease_until`` (database clock),
which the owner's heartbeat pushes forward. ``attempt`` counts claims and is the fencing token of
every write from an execution; ``leases_lost`` counts the leases that expired under a running fit
(its owner presumed dead), which the reaper limits. Fits left ``running`` by a server before this
revision get no lease: the first reaper pass treats them as expired.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("fits") as batch:
        batch.add_column(sa.Column("owner", sa.String(128), nullable=True))
        batch.add_column(sa.Column("attempt", sa.Integer(), nullable=False,
                                   server_default="0"))
        batch.add_column(sa.Column("leases_lost", sa.Integer(), nullable=False,
                                   server_default="0"))
        batch.add_column(sa.Column("lease_until", sa.DateTime(timezone=True), nullable=True))
    op.create_index("ix_fits_status_lease", "fits", ["status", "lease_until"])


def downgrade() -> None:
    op.drop_index("ix_fits_status_lease", table_name="fits")
    with op.batch_alter_table("fits") as batch:
        for column in ("lease_until", "leases_lost", "attempt", "owner"):
            batch.drop_column(column)

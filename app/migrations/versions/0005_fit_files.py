"""fit_files: the sha256 of every file a fit keeps in the store.

A fit's reports, plot data and the plots drawn since live in the store (``HITCHFIT_STORE_URL``:
a directory or a bucket) under ``fits/<id>/<path>``; each has a row here with the sha256 its
bytes must hash to when read back, so bytes changed in the store are refused instead of served.
Fits from before this revision have no rows; their files are served as they are.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "fit_files",
        sa.Column("fit_id", sa.String(32), sa.ForeignKey("fits.id", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("path", sa.String(255), primary_key=True),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("size_bytes", sa.Integer(), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("fit_files")

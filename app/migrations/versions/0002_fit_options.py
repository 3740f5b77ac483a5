"""fits.options: the engine's options (FitOptions.to_dict()) beside the client's request.

The request is kept as the client sent it (GET /fits/{id} echoes it); the worker fits the stored
options. Fits queued before this revision have none and are translated from their request.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("fits") as batch:
        batch.add_column(sa.Column("options", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("fits") as batch:
        batch.drop_column("options")

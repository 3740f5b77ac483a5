"""fit_units: the load cases of a fit spread over a cluster, one row each.

A fit run on a Dask cluster is split into units, one per load case (``unit``, its index in the
fit's plan), written when the fit is claimed under claim ``fit_attempt`` of the fit. A unit's
``attempt`` counts its starts (the fencing token of its execution's writes), ``worker`` says
where it ran, ``progress`` and ``weight`` make the fit's progress, ``budget_s`` is its share of
the fit's time budget, ``run_ids`` the runs of its load case (all a unit reads), and ``result`` keeps its load case's result until the last unit
assembles the report. Fits run by the local process pool have no unit rows.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "fit_units",
        sa.Column("fit_id", sa.String(32), sa.ForeignKey("fits.id", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("unit", sa.Integer(), primary_key=True),
        sa.Column("fit_attempt", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False, server_default="queued"),
        sa.Column("attempt", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("worker", sa.String(255), nullable=True),
        sa.Column("weight", sa.Float(), nullable=False, server_default="1"),
        sa.Column("progress", sa.Float(), nullable=False, server_default="0"),
        sa.Column("budget_s", sa.Float(), nullable=True),
        sa.Column("run_ids", sa.JSON(), nullable=True),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=True),
    )


def downgrade() -> None:
    op.drop_table("fit_units")

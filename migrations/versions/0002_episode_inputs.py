"""User inputs sent with an upload (external detections): ``episodes.inputs``.

Revision ID: 0002_episode_inputs
Revises: 0001_initial
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002_episode_inputs"
down_revision = "0001_initial"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.add_column(sa.Column("inputs", sa.JSON(), nullable=False, server_default=sa.text("'{}'")))


def downgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.drop_column("inputs")

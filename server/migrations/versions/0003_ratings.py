"""Blinded expert rating: sessions of replays under random ids, and their scores."""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"


def upgrade() -> None:
    op.create_table(
        "rating_sessions",
        sa.Column("id", sa.String(36), primary_key=True),
        sa.Column("rater", sa.String(36), nullable=False, index=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("closed_at", sa.DateTime(timezone=True)),
    )
    op.create_table(
        "rating_items",
        sa.Column("id", sa.String(36), primary_key=True),
        sa.Column("session_id", sa.String(36), nullable=False, index=True),
        sa.Column("position", sa.Integer, nullable=False),
        sa.Column("scan_id", sa.String(36), nullable=False),
        sa.Column("policy", sa.String(200), nullable=False, index=True),
        sa.Column("checkpoint_hash", sa.String(128)),
        sa.Column("score", sa.Integer),
        sa.Column("comment", sa.Text),
        sa.Column("scored_at", sa.DateTime(timezone=True)),
    )


def downgrade() -> None:
    op.drop_table("rating_items")
    op.drop_table("rating_sessions")

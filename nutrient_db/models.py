"""Nutrient tables, modelled on USDA FoodData Central (FDC), on the one shared Base.

    nutrient_release   one row per loaded release (SR28, an FDC download, the shipped bundle)
        └── food       one row per food of that release (fdc_id and/or SR ndb_number)
              ├── food_nutrient   amount per 100 g edible portion of one nutrient
              ├── food_portion    household measures: amount x unit (+ modifier) = gram_weight
              └── food_density    the food's density for each kind of measured volume
                                  (envelope, solid, liquid), with its sd and source
    nutrient           nutrient definitions (per source: SR28 Nutr_No or FDC nutrient.id)
    measure_unit       FDC measure units (1000 = cup, 9999 = undetermined: unit text in modifier)
    food_label         segmenter class -> food (editable by an admin)

SR28 portions are stored the way FDC stores SR Legacy ones: measure_unit_id 9999 and the
measure text ("cup, chopped") in `modifier`. `food_portion.volume_ml` is the parsed volume of
the measure (None when it is not a volume, e.g. "1 large"), filled by the importers.
`nutrient.core` names the nutrients FoodRecord needs (energy_kcal, protein_g, ...), with
`core_priority` ordering alternatives (FDC energy 1008 before 2048 before 2047).
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from core.db import Base

UNDETERMINED_UNIT_ID = 9999


def utcnow() -> datetime:
    return datetime.now(UTC)


class NutrientRelease(Base):
    """A loaded release. Re-importing a release of the same name replaces its rows."""

    __tablename__ = "nutrient_release"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)  # e.g. "USDA SR28"
    version: Mapped[str] = mapped_column(String(200))  # shown as nutrient_db_version
    source: Mapped[str] = mapped_column(String(20))  # "sr28" | "fdc" | "bundle"
    source_path: Mapped[str | None] = mapped_column(Text)
    source_sha256: Mapped[str | None] = mapped_column(String(64))
    food_count: Mapped[int] = mapped_column(Integer, default=0)
    nutrient_value_count: Mapped[int] = mapped_column(Integer, default=0)
    portion_count: Mapped[int] = mapped_column(Integer, default=0)
    loaded_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    foods: Mapped[list[Food]] = relationship(back_populates="release", passive_deletes=True)


class Food(Base):
    __tablename__ = "food"
    __table_args__ = (
        UniqueConstraint("release_id", "ndb_number", name="uq_food_release_ndb"),
        UniqueConstraint("release_id", "fdc_id", name="uq_food_release_fdc"),
        Index("ix_food_ndb_number", "ndb_number"),
        Index("ix_food_fdc_id", "fdc_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    release_id: Mapped[int] = mapped_column(ForeignKey("nutrient_release.id", ondelete="CASCADE"), index=True)
    fdc_id: Mapped[int | None] = mapped_column(Integer)
    ndb_number: Mapped[str | None] = mapped_column(String(8))
    data_type: Mapped[str] = mapped_column(String(40))  # sr28, sr_legacy_food, foundation_food, ...
    description: Mapped[str] = mapped_column(Text)
    food_group_code: Mapped[str | None] = mapped_column(String(16))
    food_group: Mapped[str | None] = mapped_column(String(200))

    release: Mapped[NutrientRelease] = relationship(back_populates="foods")
    portions: Mapped[list[FoodPortion]] = relationship(order_by="FoodPortion.seq_num", passive_deletes=True)
    densities: Mapped[list[FoodDensity]] = relationship(passive_deletes=True)


class Nutrient(Base):
    """A nutrient definition of one source. nutrient_nbr is the SR number ("208")."""

    __tablename__ = "nutrient"
    __table_args__ = (UniqueConstraint("source", "source_id", name="uq_nutrient_source"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    source: Mapped[str] = mapped_column(String(20))  # "sr28" | "fdc"
    source_id: Mapped[int] = mapped_column(Integer)  # SR28 Nutr_No or FDC nutrient.id
    nutrient_nbr: Mapped[str | None] = mapped_column(String(16), index=True)
    name: Mapped[str] = mapped_column(String(200))
    unit_name: Mapped[str] = mapped_column(String(20))
    tagname: Mapped[str | None] = mapped_column(String(40))
    rank: Mapped[int | None] = mapped_column(Integer)
    core: Mapped[str | None] = mapped_column(String(40))
    core_priority: Mapped[int | None] = mapped_column(Integer)


class FoodNutrient(Base):
    __tablename__ = "food_nutrient"
    __table_args__ = (UniqueConstraint("food_id", "nutrient_id", name="uq_food_nutrient"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    food_id: Mapped[int] = mapped_column(ForeignKey("food.id", ondelete="CASCADE"))
    nutrient_id: Mapped[int] = mapped_column(ForeignKey("nutrient.id"), index=True)
    amount: Mapped[float] = mapped_column(Float)  # per 100 g edible portion, in nutrient.unit_name


class MeasureUnit(Base):
    __tablename__ = "measure_unit"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    name: Mapped[str] = mapped_column(String(100))


class FoodPortion(Base):
    __tablename__ = "food_portion"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    food_id: Mapped[int] = mapped_column(ForeignKey("food.id", ondelete="CASCADE"), index=True)
    seq_num: Mapped[int | None] = mapped_column(Integer)
    amount: Mapped[float | None] = mapped_column(Float)
    measure_unit_id: Mapped[int] = mapped_column(ForeignKey("measure_unit.id"))
    portion_description: Mapped[str | None] = mapped_column(Text)
    modifier: Mapped[str | None] = mapped_column(Text)
    gram_weight: Mapped[float] = mapped_column(Float)
    data_points: Mapped[int | None] = mapped_column(Integer)
    volume_ml: Mapped[float | None] = mapped_column(Float)


class FoodDensity(Base):
    """A food's density for one kind of measured volume, and where it came from.

    kind: "envelope" (a heap of pieces, air included: bulk density), "solid" (an item's own
    volume: the apparent density of the piece) or "liquid" (nutrient_db/density_kinds.py)
    method: envelope "household_measure" | "fao_infoods" | "food_group" | "all_foods";
            solid "piece_dimensions" | "fao_infoods" | "composition" | "composition_porosity"
            | "food_group" | "all_foods"; liquid "composition" | "fao_infoods" |
            "household_measure" | "food_group" | "all_foods"
    source: human-readable provenance, e.g. "USDA household weight: 1 cup = 158 g"
    """

    __tablename__ = "food_density"
    __table_args__ = (
        CheckConstraint("density_g_per_ml > 0", name="ck_food_density_positive"),
        CheckConstraint("kind IN ('envelope', 'solid', 'liquid')", name="ck_food_density_kind"),
    )

    food_id: Mapped[int] = mapped_column(ForeignKey("food.id", ondelete="CASCADE"), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16), primary_key=True)
    density_g_per_ml: Mapped[float] = mapped_column(Float)
    density_sd_g_per_ml: Mapped[float] = mapped_column(Float)
    method: Mapped[str] = mapped_column(String(40))
    source: Mapped[str] = mapped_column(Text)


class FoodLabel(Base):
    """Segmenter class -> food, by SR NDB number and/or FDC id."""

    __tablename__ = "food_label"
    __table_args__ = (CheckConstraint("ndb_number IS NOT NULL OR fdc_id IS NOT NULL", name="ck_food_label_target"),)

    label: Mapped[str] = mapped_column(String(64), primary_key=True)
    ndb_number: Mapped[str | None] = mapped_column(String(8))
    fdc_id: Mapped[int | None] = mapped_column(Integer)
    is_default: Mapped[bool] = mapped_column(Boolean, default=True)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # Raised by the database on every change: caches compare its sum, which no writer's clock moves.
    revision: Mapped[int] = mapped_column(Integer, default=0, server_default="0")

"""FoodRepository on the shipped bundle, on SQLite (FTS5) and PostgreSQL (tsvector) alike."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import update

from core.errors import InvalidInput, NotFound
from core.food_classes import DEFAULT_FOODS, FOOD_CLASSES
from nutrient_db.density import US_CUP_ML
from nutrient_db.models import NutrientRelease, utcnow
from nutrient_db.repository import FoodRepository


def test_every_segmenter_class_resolves(bundle_repo):
    for label in FOOD_CLASSES:
        food = bundle_repo.resolve(label, None, None)
        assert food is not None, label
        assert food.ndb_number == DEFAULT_FOODS[label]
        assert food.density_g_per_ml > 0 and food.density_source


def test_resolve_precedence(bundle_repo):
    # an explicit ndb_number wins over the label; an unknown one falls back to the label
    assert bundle_repo.resolve("rice", "11205", None).ndb_number == "11205"
    assert bundle_repo.resolve("rice", "99999", None).ndb_number == "20045"
    assert bundle_repo.resolve(None, "1129", None).ndb_number == "01129"  # 4-digit form of 01129
    assert bundle_repo.resolve("no_such_class", None, None) is None
    assert bundle_repo.resolve(None, None, None) is None


def test_rice_record(bundle_repo):
    rice = bundle_repo.resolve("rice", None, None)
    assert rice.description == "Rice, white, long-grain, regular, enriched, cooked"
    assert rice.energy_kcal_per_100g == 130.0
    # the bundle stores the density to 5 significant figures: at most half a unit of the 5th off
    assert rice.density_g_per_ml == pytest.approx(158.0 / US_CUP_ML, rel=5e-5)
    assert rice.density_source == "USDA household weight: 1 cup = 158 g"


@pytest.mark.parametrize(
    ("q", "expected_first"),
    [
        ("white rice cooked", "Rice, white"),
        ("cucumber", "Cucumber"),
        ("egg hard boiled", "Egg, whole, cooked, hard-boiled"),
        ("chickpeas boiled", "Chickpeas (garbanzo beans, bengal gram), mature seeds, cooked, boiled"),
        ("Potatoes mashed", "Potatoes, mashed"),  # stemming and case
    ],
)
def test_search_ranks_matches(bundle_repo, q, expected_first):
    results = bundle_repo.search(q, 5)
    assert results, q
    assert results[0]["description"].startswith(expected_first)
    for r in results:
        assert r["energy_kcal_per_100g"] is not None and r["density"]["density_g_per_ml"] > 0


def test_search_every_word_must_match_and_syntax_is_inert(bundle_repo):
    assert bundle_repo.search("cucumber zzzqqq", 5) == []
    # quotes, operators and SQL are just characters: no error, no injection
    assert isinstance(bundle_repo.search('"; DROP TABLE food; --', 5), list)
    assert bundle_repo.search("cucumber", 1)  # the table is still there
    assert bundle_repo.search("NEAR AND OR NOT *", 5) == []
    assert bundle_repo.search("   ", 5) == []
    assert len(bundle_repo.search("rice", 100)) == 100


def test_search_limits(bundle_repo):
    with pytest.raises(InvalidInput, match="between 1 and 100"):
        bundle_repo.search("rice", 0)
    with pytest.raises(InvalidInput, match="at most 200"):
        bundle_repo.search("a" * 201, 5)


def test_get_and_not_found(bundle_repo):
    food_id = bundle_repo.search("egg whole cooked hard boiled", 1)[0]["id"]
    detail = bundle_repo.get(food_id)
    assert detail["ndb_number"] == "01129"
    assert [p["modifier"] for p in detail["portions"]] == ["cup, chopped", "tbsp", "large"]
    assert {n["nutrient_nbr"] for n in detail["nutrients"]} >= {"208", "203", "204", "205"}
    assert detail["density"]["method"] == "household_measure"
    with pytest.raises(NotFound, match="no food with id"):
        bundle_repo.get(10**9)


def test_version_names_the_release(bundle_repo):
    assert bundle_repo.version().startswith("USDA SR28 (2015, rev. 2016)")


def test_label_map_edit(bundle_repo):
    try:
        row = bundle_repo.set_label("rice", "20044")  # raw rice
        assert row["is_default"] is False and row["food_description"].startswith(
            "Rice, white, long-grain, regular, raw"
        )
        assert bundle_repo.resolve("rice", None, None).ndb_number == "20044"
        extra = bundle_repo.set_label("basmati", "20045")
        assert extra["is_segmenter_class"] is False
        assert "basmati" in [r["label"] for r in bundle_repo.labels()]
    finally:
        bundle_repo.set_label("rice", "20045")
    assert bundle_repo.resolve("rice", None, None).ndb_number == "20045"
    with pytest.raises(InvalidInput, match="no loaded food has NDB number 99999"):
        bundle_repo.set_label("rice", "99999")
    with pytest.raises(InvalidInput, match="not a class name"):
        bundle_repo.set_label("Rice Bowl", "20045")
    with pytest.raises(InvalidInput, match="4 or 5 digits"):
        bundle_repo.set_label("rice", "abc")
    with pytest.raises(NotFound, match="not mapped"):
        bundle_repo.label("never_set")
    assert bundle_repo.label("egg")["ndb_number"] == "01129"


def test_cached_lookups_follow_changes_made_by_another_process(bundle_repo):
    # Another process on the same database: a repository of its own, with its own cache.
    other = FoodRepository(bundle_repo._session_factory)
    assert bundle_repo.resolve("rice", None, None).ndb_number == "20045"  # now cached
    try:
        other.set_label("rice", "20044")
        assert bundle_repo.resolve("rice", None, None).ndb_number == "20044"
    finally:
        other.set_label("rice", "20045")
    assert bundle_repo.resolve("rice", None, None).ndb_number == "20045"
    # An import replaces a release's row, with a new loaded_at (nutrient_db.loading.begin_release).
    version = bundle_repo.version()
    with bundle_repo._session_factory() as s:
        s.execute(update(NutrientRelease).values(version=NutrientRelease.version + " (again)", loaded_at=utcnow()))
        s.commit()
    try:
        assert bundle_repo.version() == version + " (again)"
    finally:
        with bundle_repo._session_factory() as s:
            s.execute(update(NutrientRelease).values(version=version, loaded_at=utcnow()))
            s.commit()
    assert bundle_repo.version() == version


def test_a_label_changed_on_a_host_whose_clock_is_behind_still_empties_the_cache(bundle_repo, monkeypatch):
    other = FoodRepository(bundle_repo._session_factory)
    assert bundle_repo.resolve("rice", None, None).ndb_number == "20045"  # now cached
    behind = datetime(2001, 1, 1, tzinfo=UTC)
    monkeypatch.setattr("nutrient_db.repository.utcnow", lambda: behind)
    try:
        other.set_label("rice", "20044")
        assert bundle_repo.resolve("rice", None, None).ndb_number == "20044"
        other.set_label("rice", "20045")
        assert bundle_repo.resolve("rice", None, None).ndb_number == "20045"
    finally:
        other.set_label("rice", "20045")


def test_a_release_replaced_on_a_host_whose_clock_is_behind_still_empties_the_cache(bundle_repo, monkeypatch):
    # A second release, loaded by a host whose clock is behind: the bundle's loaded_at stays the
    # newest, so only the replaced release's id can tell the cache that it changed. SQLite hands
    # the highest rowid out again once its row is deleted unless the new row exists first.
    from sqlalchemy import delete

    from nutrient_db.loading import begin_release

    monkeypatch.setattr("nutrient_db.loading.utcnow", lambda: datetime(2001, 1, 1, tzinfo=UTC))
    engine = bundle_repo._session_factory.kw["bind"]

    def load(version: str) -> int:
        with engine.begin() as conn:
            return begin_release(
                conn, name="behind", version=version, source="fdc", source_path=None, source_sha256=None
            )

    first = load("v1")
    try:
        assert bundle_repo.version().endswith("; v1")  # now cached
        second = load("v2")
        assert second > first
        assert bundle_repo.version().endswith("; v2")
    finally:
        with engine.begin() as conn:
            conn.execute(delete(NutrientRelease).where(NutrientRelease.name == "behind"))
    assert ";" not in bundle_repo.version()


def test_the_lookup_cache_is_bounded(bundle_repo, monkeypatch):
    import nutrient_db.repository as repository

    monkeypatch.setattr(repository, "MAX_CACHED_LOOKUPS", 3)
    repo = FoodRepository(bundle_repo._session_factory)
    for fdc_id in range(10**9, 10**9 + 10):  # foods no release holds, as a client may name
        assert repo.resolve(None, None, fdc_id) is None
    assert len(repo._resolved) == 3
    assert repo.resolve("rice", None, None).ndb_number == "20045"  # still answered, uncached


def test_free_text_resolves_to_the_foods_first_search_hit(bundle_repo):
    # A participant's words: the food GET /v1/foods ranks first for them.
    food = bundle_repo.resolve_text("rice white long-grain cooked")
    assert food is not None and "Rice" in food.description
    assert food.description == bundle_repo.search("rice white long-grain cooked", 1)[0]["description"]
    assert bundle_repo.resolve_text("xyzzy plugh") is None and bundle_repo.resolve_text("  ") is None

"""What a named food looks like: its typical colours, to tell the participant's foods apart.

When a participant names several foods and taps none, the segmenter's instances are paired with
the names by colour (prompts.assign_named_items): rice is white, broccoli green, carrots orange.
`expected_colours(name)` reads a food's typical colours from its name (free text such as
"grilled chicken" or a nutrient-table description such as "Rice, white, long-grain, cooked"),
`instance_colour(rgb, mask)` measures an instance's, `colour_distance` compares them, and
`colour_region` finds where on the dishes the one region of a food's colour lies (for a named
food the segmenter missed).

The table holds the colours of foods as they are usually served (cooked where they are eaten
cooked), in sRGB, from common knowledge. They are broad on purpose: lighting, white balance and
cooking move a food's colour by more than the table could resolve, so the pairing only acts
when one pairing is clearly better than every other (prompts.py decides that margin). A name
holding a dish whose look varies too much to say (soup, sauce, dressing, pie: `_DISHES`), even
with foods the table knows ("Soup, chicken noodle"), gives None, and so does a name the table
does not know: such an item is never paired by colour.
"""

from __future__ import annotations

import re

import cv2
import numpy as np

RGB = tuple[int, int, int]

# (phrases, colours): a phrase matches a name holding all its words (singular or plural, any
# order, as nutrient-table descriptions put them: "Beans, snap, green"); a phrase inside a
# longer one that matches counts as the longer ("sweet potato", not "potato"). A name holding
# several foods expects the colours of each: word order does not say which food it is ("egg
# noodles" and "carrot cake" are named last, "Noodles, egg" and "Fish, salmon" first or second),
# and a broader expectation only makes a pairing less sure. When the name says one of a food's
# colours' keys ("Peppers, sweet, red"), only that colour is expected of that food.
_TABLE: tuple[tuple[tuple[str, ...], dict[str, RGB]], ...] = (
    # grains and starches
    (("rice",), {"white": (235, 230, 215)}),
    (("brown rice", "wild rice", "fried rice"), {"brown": (185, 145, 95)}),
    (("pasta", "spaghetti", "noodle", "macaroni", "penne", "lasagna"), {"yellow": (232, 200, 140)}),
    (("bread", "toast", "bun", "bagel", "baguette", "roll"), {"crust": (200, 150, 95), "crumb": (235, 215, 175)}),
    (("oatmeal", "porridge", "oat"), {"beige": (200, 175, 135)}),
    (("couscous", "quinoa", "bulgur"), {"yellow": (220, 195, 140)}),
    (("potato",), {"yellow": (225, 205, 150)}),
    (("mashed potato",), {"cream": (238, 222, 180)}),
    (("french fries", "fries", "potato chips", "hash brown"), {"golden": (215, 165, 75)}),
    (("sweet potato", "yam"), {"orange": (225, 125, 50)}),
    (("corn", "maize", "polenta"), {"yellow": (240, 200, 60)}),
    (("pancake", "waffle", "crepe"), {"golden": (205, 150, 80)}),
    (("tortilla",), {"cream": (230, 205, 160)}),
    (("cake",), {"brown": (190, 140, 90)}),
    (("brownie", "chocolate"), {"brown": (80, 50, 35)}),
    (("cookie", "biscuit", "cracker"), {"golden": (195, 145, 85)}),
    # meat, fish, eggs, pulses, dairy
    (("chicken", "turkey"), {"tan": (215, 185, 140)}),
    (("fried chicken", "nugget", "schnitzel", "cutlet"), {"golden": (185, 120, 60)}),
    (("beef", "steak", "hamburger", "burger", "meatball", "meatloaf", "lamb", "mutton"), {"brown": (120, 75, 55)}),
    (("sausage", "hot dog", "frankfurter"), {"brown": (165, 95, 70)}),
    (("pork",), {"tan": (200, 160, 130)}),
    (("ham", "bacon"), {"pink": (210, 120, 110)}),
    (("fish", "cod", "tilapia", "haddock", "pollock", "sole", "halibut"), {"white": (235, 225, 205)}),
    (("salmon", "trout"), {"pink": (235, 135, 95)}),
    (("tuna",), {"tan": (180, 145, 115)}),
    (("shrimp", "prawn"), {"pink": (240, 160, 130)}),
    (("egg",), {"white": (240, 238, 230), "yellow": (245, 190, 50)}),
    (("scrambled egg", "omelet", "omelette"), {"yellow": (245, 210, 100)}),
    (("tofu",), {"white": (235, 230, 210)}),
    (("bean",), {"brown": (130, 70, 50), "white": (220, 200, 160), "black": (45, 35, 35), "red": (130, 40, 40)}),
    (("green bean", "snap bean", "bean snap", "string bean"), {"green": (90, 140, 60)}),
    (("chickpea", "garbanzo", "hummus", "falafel"), {"beige": (215, 180, 120)}),
    (("lentil", "dal", "dhal"), {"brown": (150, 110, 70), "red": (210, 120, 60), "green": (120, 120, 60)}),
    (("pea", "edamame"), {"green": (110, 170, 70)}),
    (("cheese",), {"yellow": (240, 200, 100), "white": (240, 238, 225)}),
    (("cottage cheese", "ricotta", "mozzarella", "feta"), {"white": (240, 238, 225)}),
    (("yogurt", "yoghurt", "milk", "cream"), {"white": (245, 243, 235)}),
    (("nut", "almond", "peanut", "walnut", "cashew", "pecan", "hazelnut"), {"brown": (180, 130, 80)}),
    # vegetables
    (("broccoli",), {"green": (75, 120, 50)}),
    (("cucumber", "zucchini", "courgette"), {"flesh": (165, 195, 115), "green": (60, 100, 40)}),
    (("lettuce", "salad", "spinach", "kale", "arugula", "rocket", "mixed greens", "chard"), {"green": (100, 150, 60)}),
    (("cabbage",), {"green": (190, 210, 160), "red": (120, 50, 90)}),
    (("carrot",), {"orange": (235, 120, 35)}),
    (("tomato",), {"red": (210, 50, 40)}),
    (("pepper", "capsicum", "paprika"), {"red": (210, 40, 35), "green": (70, 140, 50), "yellow": (240, 200, 40)}),
    (("onion",), {"white": (225, 215, 200), "red": (150, 80, 120)}),
    (("mushroom",), {"brown": (170, 140, 110)}),
    (("eggplant", "aubergine"), {"purple": (80, 50, 80), "flesh": (200, 180, 130)}),
    (("beet", "beetroot"), {"red": (130, 30, 60)}),
    (("cauliflower",), {"white": (235, 230, 210)}),
    (("asparagus", "celery", "leek"), {"green": (140, 175, 90)}),
    (("avocado", "guacamole"), {"green": (160, 180, 70)}),
    (("olive",), {"black": (60, 55, 40), "green": (120, 130, 50)}),
    (("pumpkin", "squash", "butternut"), {"orange": (235, 150, 50)}),
    # fruit
    (("apple",), {"red": (190, 40, 40), "green": (160, 200, 80), "flesh": (240, 230, 190)}),
    (("banana",), {"yellow": (240, 222, 130)}),
    (("orange", "mandarin", "tangerine", "clementine"), {"orange": (240, 140, 30)}),
    (("strawberry", "raspberry"), {"red": (200, 35, 45)}),
    (("blueberry", "blackberry"), {"blue": (60, 60, 110)}),
    (("grape",), {"purple": (100, 50, 80), "green": (170, 200, 90)}),
    (("watermelon",), {"red": (230, 70, 75)}),
    (("melon", "cantaloupe"), {"orange": (240, 170, 100)}),
    (("pineapple", "mango", "peach", "apricot"), {"yellow": (245, 190, 65)}),
    (("kiwi",), {"green": (140, 170, 60)}),
    (("lemon",), {"yellow": (245, 225, 80)}),
    (("cherry",), {"red": (140, 20, 40)}),
    (("pear",), {"yellow": (210, 210, 120)}),
    # drinks
    (("tea",), {"brown": (150, 90, 40)}),
    (("coffee", "espresso"), {"brown": (90, 55, 35)}),
    (("orange juice",), {"orange": (245, 160, 40)}),
)

_WORD = re.compile(r"[a-z]+")
# Colour words that also name a food: in "orange pepper" the pepper is the food.
_COLOUR_FOODS = frozenset({"orange"})
# Dishes whose look the foods in their name do not give ("Soup, chicken noodle", "apple pie",
# "Muffins, blueberry"): a name holding one of these words says no colour.
_DISHES = frozenset({"soup", "sauce", "dressing", "gravy", "stew", "curry", "casserole", "pie", "sandwich", "muffin"})


def _stem(word: str) -> str:
    """A word's singular, as far as food names need: tomatoes -> tomato, berries -> berry."""
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("oes", "ches", "shes")) and len(word) > 4:
        return word[:-2]
    if word.endswith("s") and not word.endswith("ss") and len(word) > 3:
        word = word[:-1]
    if word.endswith("ie") and len(word) > 4:  # cookie and cookies alike (cookies -> cooky above)
        return word[:-2] + "y"
    return word


def _words(text: str) -> list[str]:
    return [_stem(w) for w in _WORD.findall(text.lower())]


# Each phrase's words, once: (words, index of its table row).
_PHRASES = tuple((frozenset(_words(phrase)), k) for k, (phrases, _) in enumerate(_TABLE) for phrase in phrases)
# Shading and exposure move a food's lightness most: it counts this much in a colour distance.
_LIGHTNESS_WEIGHT = 0.5


def _distances(expected: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(..., K) distances of seen colours (..., 3) to each expected colour (K, 3), CIELAB with
    lightness weighted by _LIGHTNESS_WEIGHT."""
    d = np.asarray(seen, np.float64)[..., None, :] - np.asarray(expected, np.float64)
    d[..., 0] *= _LIGHTNESS_WEIGHT
    return np.sqrt((d * d).sum(axis=-1))


def _lab(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) sRGB 0..255 -> (N, 3) CIELAB (L 0..100)."""
    px = np.asarray(rgb, np.float32).reshape(-1, 1, 3) / 255.0
    return cv2.cvtColor(px, cv2.COLOR_RGB2LAB).reshape(-1, 3)


def expected_colours(name: str | None) -> np.ndarray | None:
    """(K, 3) CIELAB colours a food of this name usually shows, or None when the table does not
    know the name (module docstring)."""
    if not name:
        return None
    present = set(_words(name))
    if present & _DISHES:
        return None
    matched = [(need, k) for need, k in _PHRASES if need <= present]
    # a colour that also names a food is the colour when the name holds another food ("orange pepper")
    matched = [(need, k) for need, k in matched if not need <= _COLOUR_FOODS] or matched
    foods = {k for need, k in matched if not any(need < other for other, _ in matched)}
    if not foods:
        return None
    expected = []
    for k in sorted(foods):
        colours = _TABLE[k][1]
        expected += [rgb for key, rgb in colours.items() if key in present] or list(colours.values())
    return _lab(np.array(expected))


def instance_colour(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """(3,) CIELAB median colour of an instance's pixels away from its edge (where it blends
    with what surrounds it), or None for an empty mask. rgb : (H, W, 3) uint8; mask : (H, W) bool."""
    m8 = mask.astype(np.uint8)
    core = cv2.erode(m8, np.ones((5, 5), np.uint8)).astype(bool)
    pixels = rgb[core] if np.count_nonzero(core) >= 20 else rgb[mask]
    if len(pixels) == 0:
        return None
    return np.median(_lab(pixels), axis=0)


def colour_distance(expected: np.ndarray, seen: np.ndarray) -> float:
    """The smallest distance from a seen colour to any of a food's expected colours, CIELAB units
    with lightness counted half (shading and exposure move lightness most)."""
    return float(_distances(expected, seen).min())


def colour_region(
    rgb: np.ndarray,
    expected: np.ndarray,
    within: np.ndarray,
    *,
    max_distance: float,
    min_area_px: int,
    max_share: float = 0.4,
) -> tuple[float, float] | None:
    """Where in `within` the one region of a food's colour lies: the (x, y) pixel deepest inside
    the largest connected region of pixels within max_distance of an expected colour, or None
    when there is none of min_area_px, when a second one half its size exists (which of them
    is the food?), or when it fills more than max_share of `within` (the dish has the food's
    colour). rgb : (H, W, 3) uint8; expected : (K, 3) CIELAB; within : (H, W) bool."""
    ys, xs = np.nonzero(within)
    if len(ys) < min_area_px:
        return None
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    lab = _lab(rgb[y0:y1, x0:x1]).reshape(y1 - y0, x1 - x0, 3)
    distance = np.full(lab.shape[:2], np.inf)
    for c in np.asarray(expected):  # one colour at a time: a (h, w, K, 3) difference is large
        distance = np.minimum(distance, _distances(c[None], lab)[..., 0])
    near = ((distance <= max_distance) & within[y0:y1, x0:x1]).astype(np.uint8)
    near = cv2.morphologyEx(near, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(near, connectivity=8)
    if n < 2:
        return None
    areas = np.sort(stats[1:, cv2.CC_STAT_AREA])[::-1]
    if areas[0] < min_area_px or (len(areas) > 1 and areas[1] >= 0.5 * areas[0]):
        return None
    if areas[0] > max_share * len(ys):
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    # padded: OpenCV counts beyond the image as inside, which puts a region on the crop's edge
    # (a plate running off the frame) deepest at that edge
    region = np.pad((labels == best).astype(np.uint8), 1)
    inside = cv2.distanceTransform(region, cv2.DIST_L2, 3)[1:-1, 1:-1]
    y, x = np.unravel_index(int(np.argmax(inside)), inside.shape)
    return float(x0 + x), float(y0 + y)

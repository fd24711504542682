"""The benchmark's vocabulary: shapes, textures, and the train / held-out splits.

Everything here is static Python data (tuples and numpy arrays). Task samplers turn it into jnp arrays
once; geometry for rendering lives in `geometry.py`, keyed by the same shape indices.

Indices are part of the benchmark's frozen format: never reorder, only append (and bump
`BENCHMARK_VERSION` in `version.py` when you do).
"""
from __future__ import annotations

import dataclasses

import numpy as np

# Workspace (robot base frame, metres), as in VIMA-Bench.
WORKSPACE_X = (0.25, 0.75)
WORKSPACE_Y = (-0.5, 0.5)

# Yaw symmetry order: the shape looks the same after a turn of 2*pi/order. 0 means any turn (round).
CONTINUOUS = 0


@dataclasses.dataclass(frozen=True)
class Shape:
  name: str            # word used in prompts and logs
  kind: str            # 'pickable' or 'fixture'
  symmetry: int        # yaw symmetry order, CONTINUOUS for round things
  profile: str         # 'square', 'circle' or 'other' (the same_shape task groups by profile)
  heldout: bool        # True: only at level L3-object (never in train data)


SHAPES: tuple[Shape, ...] = (
    # pickable, train
    Shape('block', 'pickable', 4, 'square', False),
    Shape('l_block', 'pickable', 1, 'other', False),
    Shape('cross', 'pickable', 4, 'square', False),
    Shape('triangle', 'pickable', 3, 'other', False),
    Shape('ring', 'pickable', CONTINUOUS, 'circle', False),
    Shape('pentagon', 'pickable', 5, 'circle', False),
    Shape('flower', 'pickable', 5, 'circle', False),
    Shape('heart', 'pickable', 1, 'other', False),
    Shape('letter_t', 'pickable', 1, 'other', False),
    Shape('letter_v', 'pickable', 1, 'other', False),
    Shape('letter_e', 'pickable', 1, 'other', False),
    Shape('letter_a', 'pickable', 1, 'other', False),
    Shape('letter_m', 'pickable', 1, 'other', False),
    # pickable, held out (L3-object), as VIMA-Bench holds out R, diamond, hexagon, round, star
    Shape('letter_r', 'pickable', 1, 'other', True),
    Shape('diamond', 'pickable', 2, 'square', True),
    Shape('hexagon', 'pickable', 6, 'circle', True),
    Shape('round', 'pickable', CONTINUOUS, 'circle', True),
    Shape('star', 'pickable', 5, 'other', True),
    # containers / bases (fixtures: kinematic, non-colliding, drawn flat)
    Shape('bowl', 'fixture', CONTINUOUS, 'circle', False),
    Shape('container', 'fixture', 4, 'square', False),
    Shape('frame', 'fixture', 4, 'square', False),
    Shape('square', 'fixture', 4, 'square', False),
    Shape('pan', 'fixture', 1, 'circle', True),
    Shape('pallet', 'fixture', 4, 'square', True),
    # constraint fixtures (sweep tasks)
    Shape('three_sided_rectangle', 'fixture', 1, 'other', False),
    Shape('line', 'fixture', 2, 'other', False),
    # the sweep tasks' small block (pickable slot of the constraints family, pushed by the spatula)
    Shape('small_block', 'pickable', 4, 'square', False),
)

SHAPE_INDEX = {s.name: i for i, s in enumerate(SHAPES)}
NUM_SHAPES = len(SHAPES)

# Shapes a task may draw as ordinary pickable objects (the small block is reserved for the sweep tasks).
PICKABLE_TRAIN = tuple(i for i, s in enumerate(SHAPES)
                       if s.kind == 'pickable' and not s.heldout and s.name != 'small_block')
PICKABLE_HELDOUT = tuple(i for i, s in enumerate(SHAPES) if s.kind == 'pickable' and s.heldout)
BASES_TRAIN = tuple(SHAPE_INDEX[n] for n in ('bowl', 'container', 'frame', 'square'))
BASES_HELDOUT = tuple(SHAPE_INDEX[n] for n in ('pan', 'pallet'))


@dataclasses.dataclass(frozen=True)
class Texture:
  name: str
  pattern: str                     # 'flat', 'stripes', 'checkers', 'dots', 'diagonal', 'rings'
  color_a: tuple[int, int, int]    # RGB 0..255
  color_b: tuple[int, int, int]    # second colour of a pattern (unused for flat)


_RED, _GREEN, _BLUE = (200, 40, 40), (40, 160, 60), (40, 80, 200)
_YELLOW, _PURPLE, _ORANGE = (230, 200, 40), (130, 50, 170), (240, 130, 30)
_CYAN, _PINK, _WHITE = (40, 190, 200), (240, 120, 170), (235, 235, 235)
_BROWN, _BLACK, _OLIVE = (120, 75, 35), (30, 30, 30), (120, 130, 40)

TEXTURES: tuple[Texture, ...] = (
    Texture('red', 'flat', _RED, _RED),
    Texture('green', 'flat', _GREEN, _GREEN),
    Texture('blue', 'flat', _BLUE, _BLUE),
    Texture('yellow', 'flat', _YELLOW, _YELLOW),
    Texture('purple', 'flat', _PURPLE, _PURPLE),
    Texture('orange', 'flat', _ORANGE, _ORANGE),
    Texture('cyan', 'flat', _CYAN, _CYAN),
    Texture('pink', 'flat', _PINK, _PINK),
    Texture('brown', 'flat', _BROWN, _BROWN),
    Texture('white', 'flat', _WHITE, _WHITE),
    Texture('red_stripes', 'stripes', _RED, _WHITE),
    Texture('blue_stripes', 'stripes', _BLUE, _YELLOW),
    Texture('green_checkers', 'checkers', _GREEN, _WHITE),
    Texture('purple_checkers', 'checkers', _PURPLE, _ORANGE),
    Texture('yellow_dots', 'dots', _YELLOW, _BLACK),
    Texture('pink_dots', 'dots', _PINK, _BLUE),
    Texture('cyan_diagonal', 'diagonal', _CYAN, _BLACK),
    Texture('orange_diagonal', 'diagonal', _ORANGE, _GREEN),
    Texture('olive_rings', 'rings', _OLIVE, _WHITE),
    Texture('brown_checkers', 'checkers', _BROWN, _CYAN),
)
TEXTURE_INDEX = {t.name: i for i, t in enumerate(TEXTURES)}
NUM_TEXTURES = len(TEXTURES)
PATTERNS = ('flat', 'stripes', 'checkers', 'dots', 'diagonal', 'rings')


def heldout_pairings() -> np.ndarray:
  """bool [NUM_SHAPES, NUM_TEXTURES]: shape-texture pairs seen only at level L2.

  A fixed arithmetic rule holds out one pair in five, spread so that every shape keeps most of its
  textures and every texture most of its shapes in train data.
  """
  s = np.arange(NUM_SHAPES)[:, None]
  t = np.arange(NUM_TEXTURES)[None, :]
  return ((3 * s + t) % 5) == 0


LEVELS = ('L1', 'L2', 'L3-object', 'L3-combo')
SPLITS = ('train', 'eval')


def allowed_pairings(level: str, kind: str = 'pickable') -> np.ndarray:
  """bool [NUM_SHAPES, NUM_TEXTURES]: the (shape, texture) pairs a sampler may draw at `level`.

  L1 and L3-combo: train shapes in train pairings. L2: train shapes in held-out pairings only.
  L3-object: held-out shapes (any texture). Fixtures follow the same rule with the base lists.
  Train data is always L1.
  """
  if level not in LEVELS:
    raise ValueError(f'level must be one of {LEVELS}, got {level!r}')
  if kind == 'pickable':
    train_shapes, heldout_shapes = PICKABLE_TRAIN, PICKABLE_HELDOUT
  elif kind == 'base':
    train_shapes, heldout_shapes = BASES_TRAIN, BASES_HELDOUT
  else:
    raise ValueError(f"kind must be 'pickable' or 'base', got {kind!r}")
  out = np.zeros((NUM_SHAPES, NUM_TEXTURES), bool)
  held = heldout_pairings()
  if level in ('L1', 'L3-combo'):
    out[list(train_shapes)] = ~held[list(train_shapes)]
  elif level == 'L2':
    out[list(train_shapes)] = held[list(train_shapes)]
  else:
    out[list(heldout_shapes)] = True
  return out


def symmetry_period(shape_index) -> float:
  """Yaw period in radians (0.0 for continuous symmetry)."""
  order = SHAPES[int(shape_index)].symmetry
  return 0.0 if order == CONTINUOUS else 2 * np.pi / order


SYMMETRY_ORDER = np.array([s.symmetry for s in SHAPES], np.int32)
PROFILE_INDEX = {'square': 0, 'circle': 1, 'other': 2}
SHAPE_PROFILE = np.array([PROFILE_INDEX[s.profile] for s in SHAPES], np.int32)

# Sizes (metres) shared by geometry.py (what is drawn), scene.py (collision proxies) and the tasks
# (placement clearance, success radii, zones). Body frame of every object = bottom centre, z up.
PICKABLE_HALF = 0.05      # pickables fit in [-0.05, 0.05]^2 footprint ...
PICKABLE_HEIGHT = 0.04    # ... and [0, 0.04] height; physics collides them as that box
SMALL_BLOCK_SIDE = 0.03   # the sweep tasks' cube
FIXTURE_DIMS = {
    'bowl': dict(radius=0.10, rim_height=0.03, rim_width=0.012),
    'pan': dict(radius=0.11, rim_height=0.02, rim_width=0.012, handle_length=0.09, handle_width=0.025),
    'container': dict(half=0.12, wall_height=0.03, wall_width=0.012),
    'frame': dict(half=0.12, border=0.02, height=0.01),
    'square': dict(half=0.12, height=0.004),
    'pallet': dict(half=0.12, height=0.012, slats=4),
    # open side at local +x; depth along local x, width along local y (before the slot's scale)
    'three_sided_rectangle': dict(depth=0.2, width=0.2, wall_width=0.012, height=0.02),
    # a thin strip along local y
    'line': dict(length=0.2, width=0.01, height=0.002),
}

# Spatula push (sweep tasks). Reference point = centre of the plate's pushing face, at `bottom` height.
# It travels in a straight line from pose0 - start_back * u to pose1 - stop_short * u (u = unit push
# direction), so a block pushed squarely ends with its centre about stop_short - SMALL_BLOCK_SIDE / 2
# short of pose1.
SPATULA = dict(width=0.08, thickness=0.01, height=0.03, bottom=0.005, start_back=0.02, stop_short=0.05)

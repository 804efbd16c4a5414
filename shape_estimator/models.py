"""Basis models: K shapes on the same N named keypoints, their file formats and converters.

A model is the basis {B_k} of the generative model eq. (9) of Yang & Carlone (2020),
S = sum_k c_k B_k with c_k >= 0 (the NNSC convention of eq. (11)). Files are YAML
(``.yaml``/``.yml``) or numpy ``.npz`` with the same keys:

    name         str
    units        'm' (shipped models), 'cm', 'mm' or 'unitless'
    keypoints    N distinct names (left_/right_ prefixes mark mirror pairs)
    shapes       K shapes, each N points [x, y, z] in the model frame
    edges        optional pairs of keypoint indices, for drawing
    description  optional str
    shape_names  optional K distinct names of the shapes

The loader validates everything and raises :class:`ModelError` naming the file and the field,
e.g. ``car.yaml: shapes[3]: expected 24 points, got 23``. npz files are read with
``allow_pickle=False`` (strings are stored as unicode arrays).

Converters: :func:`model_from_zhou_dictionary` (MATLAB dictionaries of Zhou et al., B stored
3K x N) and :func:`model_from_pca` (mean plus signed directions, footnote 4 of the paper).
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .problem import ProblemError, minimum_visible_keypoints, validate_basis

UNITS = ('m', 'cm', 'mm', 'unitless')
REQUIRED_KEYS = ('name', 'units', 'keypoints', 'shapes')
OPTIONAL_KEYS = ('edges', 'description', 'shape_names')
YAML_SUFFIXES = ('.yaml', '.yml')
NPZ_SUFFIX = '.npz'
# Fewest keypoints of a model: a rotation, a 2D translation and one coefficient need three.
MIN_KEYPOINTS = minimum_visible_keypoints(1)


class ModelError(ValueError):
    """A model file or model value is invalid. ``source`` is the file (or 'BasisModel'),
    ``field`` the offending key (e.g. 'shapes[3]')."""

    def __init__(self, source: str, field: str, message: str):
        super().__init__(f'{source}: {field}: {message}')
        self.source = source
        self.field = field


@dataclass(frozen=True)
class BasisModel:
    """K basis shapes (K, N, 3) on N named keypoints, in ``units``, in the model frame.

    Constructing one validates it (the same checks as :func:`load_model`); ``shapes`` is
    stored as a read-only float array.
    """

    name: str
    units: str
    keypoint_names: tuple[str, ...]
    shapes: np.ndarray
    edges: tuple[tuple[int, int], ...] = ()
    description: str = ''
    shape_names: tuple[str, ...] = ()

    def __post_init__(self):
        fields = _validated_fields(self.name, self.units, self.keypoint_names, self.shapes, self.edges,
                                   self.description, self.shape_names, source='BasisModel')
        for key, value in fields.items():
            object.__setattr__(self, key, value)

    @property
    def num_shapes(self) -> int:
        return self.shapes.shape[0]

    @property
    def num_keypoints(self) -> int:
        return self.shapes.shape[1]

    def mean_shape(self) -> np.ndarray:
        """The average of the K shapes, (N, 3)."""
        return self.shapes.mean(axis=0)

    def keypoint_index(self, name: str) -> int:
        try:
            return self.keypoint_names.index(name)
        except ValueError:
            raise ModelError(self.name, 'keypoints', f'no keypoint named {name!r}') from None

    def __eq__(self, other):
        if not isinstance(other, BasisModel):
            return NotImplemented
        return (self.name == other.name and self.units == other.units
                and self.keypoint_names == other.keypoint_names and self.edges == other.edges
                and self.description == other.description and self.shape_names == other.shape_names
                and self.shapes.shape == other.shapes.shape and bool(np.array_equal(self.shapes, other.shapes)))

    __hash__ = None


# ---------------------------------------------------------------------------------- validation
def _is_integer(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _text(value, source: str, field: str, allow_empty: bool = False) -> str:
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind == 'U':
        value = str(value[()])
    if not isinstance(value, str):
        raise ModelError(source, field, f'expected a string, got {type(value).__name__} {value!r}')
    if not allow_empty and not value.strip():
        raise ModelError(source, field, 'is empty')
    return value


def _name_list(values, source: str, field: str) -> tuple[str, ...]:
    if isinstance(values, np.ndarray):
        if values.ndim != 1 or values.dtype.kind != 'U':
            raise ModelError(source, field, f'expected a 1-D array of strings, got dtype {values.dtype} '
                             f'shape {values.shape}')
        values = [str(v) for v in values]
    if isinstance(values, (str, bytes)) or not isinstance(values, (list, tuple)):
        raise ModelError(source, field, f'expected a list of names, got {type(values).__name__}')
    names = tuple(_text(v, source, f'{field}[{i}]') for i, v in enumerate(values))
    seen = {}
    for i, name in enumerate(names):
        if name in seen:
            raise ModelError(source, f'{field}[{i}]', f'duplicate name {name!r} (also {field}[{seen[name]}])')
        seen[name] = i
    return names


def _shape_array(shapes, num_points: int, source: str) -> np.ndarray:
    """(K, N, 3) finite floats; nested lists are checked shape by shape, point by point."""
    if isinstance(shapes, np.ndarray):
        if shapes.dtype.kind not in 'fiu':
            raise ModelError(source, 'shapes', f'expected a numeric array, got dtype {shapes.dtype}')
        if shapes.ndim != 3 or shapes.shape[1:] != (num_points, 3):
            raise ModelError(source, 'shapes', f'expected an array of shape (K, {num_points}, 3), '
                             f'got {shapes.shape}')
        array = shapes.astype(float)
    else:
        if isinstance(shapes, (str, bytes)) or not isinstance(shapes, (list, tuple)):
            raise ModelError(source, 'shapes', f'expected a list of shapes, got {type(shapes).__name__}')
        for k, shape in enumerate(shapes):
            if isinstance(shape, (str, bytes)) or not isinstance(shape, (list, tuple, np.ndarray)):
                raise ModelError(source, f'shapes[{k}]', f'expected a list of {num_points} points, '
                                 f'got {type(shape).__name__}')
            if len(shape) != num_points:
                raise ModelError(source, f'shapes[{k}]', f'expected {num_points} points, got {len(shape)}')
            for i, point in enumerate(shape):
                if (isinstance(point, (str, bytes)) or not isinstance(point, (list, tuple, np.ndarray))
                        or len(point) != 3 or not all(_is_number(v) for v in point)):
                    raise ModelError(source, f'shapes[{k}][{i}]', f'expected [x, y, z] numbers, got {point!r}')
        array = np.array(shapes, dtype=float).reshape(len(shapes), num_points, 3)
    if array.shape[0] < 1:
        raise ModelError(source, 'shapes', 'needs at least one shape (K >= 1), got K = 0')
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        k, i, _ = bad[0]
        raise ModelError(source, f'shapes[{k}][{i}]', f'not finite: {array[k, i].tolist()}')
    return array


def _edge_tuple(edges, num_points: int, source: str) -> tuple[tuple[int, int], ...]:
    if isinstance(edges, np.ndarray):
        if edges.size == 0:
            return ()
        if edges.dtype.kind not in 'iu' or edges.ndim != 2 or edges.shape[1] != 2:
            raise ModelError(source, 'edges', f'expected an (E, 2) integer array, got dtype {edges.dtype} '
                             f'shape {edges.shape}')
        edges = edges.tolist()
    if isinstance(edges, (str, bytes)) or not isinstance(edges, (list, tuple)):
        raise ModelError(source, 'edges', f'expected a list of [i, j] pairs, got {type(edges).__name__}')
    result = []
    for e, edge in enumerate(edges):
        if (isinstance(edge, (str, bytes)) or not isinstance(edge, (list, tuple)) or len(edge) != 2
                or not all(_is_integer(v) for v in edge)):
            raise ModelError(source, f'edges[{e}]', f'expected a pair of keypoint indices [i, j], got {edge!r}')
        i, j = int(edge[0]), int(edge[1])
        for index in (i, j):
            if not 0 <= index < num_points:
                raise ModelError(source, f'edges[{e}]', f'index {index} out of range for {num_points} keypoints')
        if i == j:
            raise ModelError(source, f'edges[{e}]', f'joins keypoint {i} to itself')
        result.append((i, j))
    return tuple(result)


def _validated_fields(name, units, keypoint_names, shapes, edges, description, shape_names,
                      source: str) -> dict:
    name = _text(name, source, 'name')
    units = _text(units, source, 'units')
    if units not in UNITS:
        raise ModelError(source, 'units', f'expected one of {", ".join(UNITS)}, got {units!r}')
    keypoint_names = _name_list(keypoint_names, source, 'keypoints')
    if len(keypoint_names) < MIN_KEYPOINTS:
        raise ModelError(source, 'keypoints', f'needs at least {MIN_KEYPOINTS} keypoints, '
                         f'got {len(keypoint_names)}')
    array = _shape_array(shapes, len(keypoint_names), source)
    for k in range(array.shape[0]):
        try:
            validate_basis(array[k:k + 1])    # the solvers' own check (all keypoints at one point)
        except ProblemError as error:
            message = str(error).removeprefix('basis: ').replace('basis shape 0 ', '')
            raise ModelError(source, f'shapes[{k}]', f'degenerate shape: {message}') from None
    flat = array.reshape(array.shape[0], -1)
    for k in range(1, len(flat)):
        same = np.flatnonzero(np.all(flat[:k] == flat[k], axis=1))
        if same.size:
            raise ModelError(source, f'shapes[{k}]', f'identical to shapes[{int(same[0])}]: the coefficients '
                             'would not be identifiable')
    array.setflags(write=False)
    edges = _edge_tuple(edges, len(keypoint_names), source)
    description = _text(description, source, 'description', allow_empty=True)
    if isinstance(shape_names, np.ndarray) and shape_names.size == 0:
        shape_names = ()
    shape_names = _name_list(shape_names, source, 'shape_names') if len(shape_names) else ()
    if shape_names and len(shape_names) != array.shape[0]:
        raise ModelError(source, 'shape_names', f'expected {array.shape[0]} names (one per shape), '
                         f'got {len(shape_names)}')
    return dict(name=name, units=units, keypoint_names=keypoint_names, shapes=array, edges=edges,
                description=description, shape_names=shape_names)


def _model_from_mapping(mapping, source: str) -> BasisModel:
    if not isinstance(mapping, dict):
        raise ModelError(source, 'top level', f'expected a mapping with keys {", ".join(REQUIRED_KEYS)}, '
                         f'got {type(mapping).__name__}')
    unknown = sorted(str(key) for key in mapping if key not in REQUIRED_KEYS + OPTIONAL_KEYS)
    if unknown:
        raise ModelError(source, unknown[0], f'unknown key (expected {", ".join(REQUIRED_KEYS + OPTIONAL_KEYS)})')
    for key in REQUIRED_KEYS:
        if key not in mapping:
            raise ModelError(source, key, 'missing required key')
    def optional(key, default):   # an absent key and YAML's null both mean "not given"
        value = mapping.get(key)
        return default if value is None else value

    fields = _validated_fields(mapping['name'], mapping['units'], mapping['keypoints'], mapping['shapes'],
                               optional('edges', ()), optional('description', ''), optional('shape_names', ()),
                               source)
    return BasisModel(**fields)


# ---------------------------------------------------------------------------------- files
def load_model(path) -> BasisModel:
    """Read and validate a model file (.yaml, .yml or .npz). Raises ModelError naming the file
    and the field at fault."""
    path = Path(path)
    source = path.name
    suffix = path.suffix.lower()
    if suffix not in YAML_SUFFIXES + (NPZ_SUFFIX,):
        raise ModelError(source, 'file', f'unknown extension {path.suffix!r} (expected .yaml, .yml or .npz)')
    if not path.is_file():
        raise ModelError(source, 'file', f'no such file: {path}')
    if suffix == NPZ_SUFFIX:
        return _load_npz(path, source)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as error:
        raise ModelError(source, 'file', f'cannot read: {error}') from None
    try:
        mapping = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ModelError(source, 'yaml', f'cannot parse: {" ".join(str(error).split())}') from None
    return _model_from_mapping(mapping, source)


def _load_npz(path: Path, source: str) -> BasisModel:
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise ModelError(source, 'npz', f'not a readable .npz archive: {error}') from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ModelError(source, 'npz', 'a single .npy array, expected an .npz archive of named arrays')
    mapping = {}
    with archive:
        for key in archive.files:
            try:
                mapping[key] = archive[key]
            except ValueError as error:
                if 'allow_pickle' in str(error):
                    raise ModelError(source, key, 'stored as an object array (needs pickle, which is never '
                                     'loaded): store strings as unicode arrays') from None
                raise ModelError(source, key, f'unreadable array: {error}') from None
    return _model_from_mapping(mapping, source)


def save_model(model: BasisModel, path) -> None:
    """Write a model as YAML (.yaml/.yml, human-readable, with keypoint names as comments) or
    .npz (unicode arrays for strings, never pickled). The file is replaced atomically."""
    if not isinstance(model, BasisModel):
        raise TypeError(f'expected a BasisModel, got {type(model).__name__}')
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in YAML_SUFFIXES + (NPZ_SUFFIX,):
        raise ModelError(path.name, 'file', f'unknown extension {path.suffix!r} (expected .yaml, .yml or .npz)')
    directory = path.parent if str(path.parent) else Path('.')
    handle, temporary = tempfile.mkstemp(dir=directory, prefix=f'.{path.name}.', suffix=suffix)
    try:
        with os.fdopen(handle, 'wb') as stream:
            if suffix == NPZ_SUFFIX:
                np.savez(stream, **_npz_arrays(model))
            else:
                stream.write(model_to_yaml(model).encode('utf-8'))
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def _npz_arrays(model: BasisModel) -> dict:
    return dict(
        name=np.array(model.name),
        units=np.array(model.units),
        keypoints=np.array(model.keypoint_names, dtype=str),
        shapes=np.asarray(model.shapes, dtype=float),
        edges=np.array(model.edges, dtype=np.int64).reshape(-1, 2),
        description=np.array(model.description),
        shape_names=np.array(model.shape_names, dtype=str),
    )


def _yaml_float(value: float) -> str:
    """Shortest round-trip repr that YAML 1.1 (PyYAML) reads back as a float: it needs a '.'
    in the mantissa ('1e-05' would be read as a string)."""
    text = repr(float(value) + 0.0)   # + 0.0 turns -0.0 into 0.0
    if 'e' in text and '.' not in text.split('e')[0]:
        mantissa, exponent = text.split('e')
        text = f'{mantissa}.0e{exponent}'
    return text


def model_to_yaml(model: BasisModel) -> str:
    """The YAML text of a model (what save_model writes): deterministic, floats exact."""
    names = model.keypoint_names
    lines = [f'# {model.name}: {model.num_shapes} shapes x {model.num_keypoints} keypoints, units {model.units}.',
             '# Model file format: see README.md, "Basis models" (load with shape_estimator.models.load_model).',
             f'name: {json.dumps(model.name)}',
             f'units: {json.dumps(model.units)}',
             f'description: {json.dumps(model.description)}',
             'keypoints:']
    lines += [f'  - {json.dumps(name)}   # {i}' for i, name in enumerate(names)]
    if model.shape_names:
        lines.append('shape_names:')
        lines += [f'  - {json.dumps(name)}   # {k}' for k, name in enumerate(model.shape_names)]
    if model.edges:
        lines.append('edges:')
        lines += [f'  - [{i}, {j}]   # {names[i]} - {names[j]}' for i, j in model.edges]
    else:
        lines.append('edges: []')
    lines.append('shapes:')
    for k, shape in enumerate(model.shapes):
        label = f': {model.shape_names[k]}' if model.shape_names else ''
        lines.append(f'  # shape {k}{label}')
        for i, point in enumerate(shape):
            lead = '  - - ' if i == 0 else '    - '
            lines.append(f'{lead}[{", ".join(_yaml_float(v) for v in point)}]   # {names[i]}')
    return '\n'.join(lines) + '\n'


# ---------------------------------------------------------------------------------- converters
def _axes_matrix(axes: str, source: str) -> np.ndarray:
    """'x,y,z'-style signed axis map: entry m names the source axis that becomes model axis m,
    e.g. 'z,-x,-y' for a source frame with x right, y down, z forward -> REP-103."""
    parts = [part.strip().lower() for part in str(axes).split(',')]
    matrix = np.zeros((3, 3))
    if len(parts) == 3:
        for row, part in enumerate(parts):
            sign = -1.0 if part.startswith('-') else 1.0
            letter = part.lstrip('+-')
            if letter in ('x', 'y', 'z'):
                matrix[row, 'xyz'.index(letter)] = sign
    if not (np.allclose(np.abs(matrix).sum(axis=0), 1) and np.allclose(np.abs(matrix).sum(axis=1), 1)):
        raise ModelError(source, 'axes', f'expected three distinct signed axes such as "x,y,z" or "z,-x,-y", '
                         f'got {axes!r}')
    return matrix


def _loadmat(path: Path):
    import scipy.io   # only the converters need scipy.io
    source = path.name
    if not path.is_file():
        raise ModelError(source, 'file', f'no such file: {path}')
    try:
        return scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except (OSError, ValueError, TypeError, NotImplementedError, scipy.io.matlab.MatReadError) as error:
        raise ModelError(source, 'mat', f'not a readable MATLAB file: {error}') from None


def _stacked_rows(matrix, source: str, key: str) -> np.ndarray:
    """Zhou et al.'s layout: a 3K x N matrix whose rows 3k..3k+2 are shape k -> (K, N, 3)."""
    array = np.asarray(matrix)
    if array.dtype.kind not in 'fiu':
        raise ModelError(source, key, f'expected a numeric matrix, got dtype {array.dtype}')
    if array.ndim == 2 and array.shape[0] % 3 == 0 and array.shape[0] > 0:
        return array.astype(float).reshape(array.shape[0] // 3, 3, array.shape[1]).transpose(0, 2, 1)
    raise ModelError(source, key, f'expected a 3K x N matrix (basis k in rows 3k..3k+2), got shape {array.shape}')


def _skeleton(skel, num_points: int, source: str):
    """Joint names and edges from a Zhou et al. 'skel' struct: skel.tree(j).name and
    skel.tree(j).children (1-based indices)."""
    tree = getattr(skel, 'tree', None)
    if tree is None:
        return None, ()
    nodes = list(np.atleast_1d(tree))
    if len(nodes) != num_points:
        raise ModelError(source, 'skel.tree', f'{len(nodes)} joints, but the basis has {num_points} keypoints')
    names, edges = [], []
    for j, node in enumerate(nodes):
        names.append(str(getattr(node, 'name', f'joint{j}')))
        for child in np.atleast_1d(getattr(node, 'children', [])).astype(int).tolist():
            edges.append((j, child - 1))
    return names, tuple(edges)


def model_from_zhou_dictionary(path, name: str | None = None, units: str = 'unitless', scale: float = 1.0,
                               axes: str = 'x,y,z', include_mean: bool = False, basis_key: str = 'B',
                               mean_key: str = 'mu', keypoint_names=None, description: str | None = None
                               ) -> BasisModel:
    """A model from a MATLAB shape dictionary in the layout of Zhou et al. (TPAMI 2017).

    ``B`` (``basis_key``) is 3K x N, basis k in rows 3k..3k+2; the shapes are used as they are
    (their nonnegative combinations, the NNSC convention of eq. (11)). ``include_mean`` puts the
    mean ``mu`` (3 x N) first as one more shape. Keypoint names and edges come from the
    ``skel`` struct when present (tree(j).name, tree(j).children, 1-based), else ``keypoint_names``
    or kp0..kpN-1. Coordinates are multiplied by ``scale`` and re-axed by ``axes`` (see
    :func:`_axes_matrix`), e.g. to turn a dictionary into metres in the REP-103 model frame.
    """
    path = Path(path)
    source = path.name
    data = _loadmat(path)
    if basis_key not in data:
        raise ModelError(source, basis_key, f'missing (variables: {", ".join(k for k in data if not k.startswith("__"))})')
    shapes = _stacked_rows(data[basis_key], source, basis_key)
    shape_names = [f'{basis_key}{k}' for k in range(len(shapes))]
    if include_mean:
        if mean_key not in data:
            raise ModelError(source, mean_key, 'missing (needed by include_mean)')
        mean = _stacked_rows(data[mean_key], source, mean_key)
        if mean.shape[0] != 1 or mean.shape[1] != shapes.shape[1]:
            raise ModelError(source, mean_key, f'expected 3 x {shapes.shape[1]}, got {np.shape(data[mean_key])}')
        shapes = np.concatenate([mean, shapes])
        shape_names.insert(0, 'mean')
    file_names, edges = _skeleton(data['skel'], shapes.shape[1], source) if 'skel' in data else (None, ())
    if keypoint_names is None:
        keypoint_names = file_names or [f'kp{i}' for i in range(shapes.shape[1])]
    if not (np.isfinite(scale) and scale > 0):
        raise ModelError(source, 'scale', f'must be > 0, got {scale}')
    shapes = scale * shapes @ _axes_matrix(axes, source).T
    if description is None:
        description = (f'converted from {source} (Zhou et al. dictionary layout, {basis_key} 3K x N'
                       f'{", mean " + mean_key + " first" if include_mean else ""}, scale {scale:g}, axes {axes})')
    return _converted(source, name or path.stem, units, keypoint_names, shapes, edges, description, shape_names)


def model_from_pca(mean, directions, name: str = 'pca', units: str = 'm', keypoint_names=None, edges=(),
                   scales=None, description: str = '', source: str = 'pca') -> BasisModel:
    """A model from a mean shape and signed principal directions (footnote 4 of the paper).

    A PCA model S = mu + sum_j a_j D_j with real a_j is the NNSC model of eq. (11) with the
    K = 2J + 1 shapes [mu, +D_1, -D_1, ..., +D_J, -D_J]: c_0 mu + sum_j (c_j+ - c_j-) D_j with
    c >= 0 gives every shape of the PCA model (c_0 = 1, a_j = c_j+ - c_j-), and c_0 also takes
    the unknown weak-perspective scale. Only the difference c_j+ - c_j- is identifiable, so
    use alpha > 0 (eq. (11)) to make the minimizer unique (it drives min(c_j+, c_j-) to 0).
    ``mean`` is (N, 3) and ``directions`` (J, N, 3); ``scales`` (J,) multiplies each direction
    (e.g. standard deviations, so that coefficients are in standard deviations).
    """
    mean = np.asarray(mean, dtype=float)
    directions = np.asarray(directions, dtype=float)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ModelError(source, 'mean', f'expected (N, 3), got {mean.shape}')
    if directions.ndim == 2 and directions.shape == mean.shape:
        directions = directions[None]
    if directions.ndim != 3 or directions.shape[1:] != mean.shape or directions.shape[0] < 1:
        raise ModelError(source, 'directions', f'expected (J, {mean.shape[0]}, 3) with J >= 1, got {directions.shape}')
    if scales is not None:
        scales = np.asarray(scales, dtype=float).reshape(-1)
        if scales.shape != (directions.shape[0],) or not np.all(np.isfinite(scales)) or np.any(scales <= 0):
            raise ModelError(source, 'scales', f'expected {directions.shape[0]} finite values > 0, got {scales}')
        directions = directions * scales[:, None, None]
    shapes = [mean]
    shape_names = ['mean']
    for j, direction in enumerate(directions, start=1):
        shapes += [direction, -direction]
        shape_names += [f'+pc{j}', f'-pc{j}']
    if keypoint_names is None:
        keypoint_names = [f'kp{i}' for i in range(mean.shape[0])]
    return _converted(source, name, units, keypoint_names, np.array(shapes), edges,
                      description or f'mean and {len(directions)} signed principal directions (footnote 4)',
                      shape_names)


def model_from_pca_file(path, name: str | None = None, units: str = 'm', scale: float = 1.0,
                        axes: str = 'x,y,z', basis_key: str = 'B', mean_key: str = 'mu') -> BasisModel:
    """:func:`model_from_pca` from a file: an .npz with ``mean`` (N, 3), ``components`` (J, N, 3)
    and optional ``stddev`` (J,) and ``keypoints`` (N names); or a MATLAB file in Zhou et al.'s
    layout whose ``mu`` (3 x N) is the mean and ``B`` (3J x N) holds the directions."""
    path = Path(path)
    source = path.name
    stddev, names, edges = None, None, ()
    if path.suffix.lower() == NPZ_SUFFIX:
        if not path.is_file():
            raise ModelError(source, 'file', f'no such file: {path}')
        try:
            with np.load(path, allow_pickle=False) as archive:
                for key in ('mean', 'components'):
                    if key not in archive.files:
                        raise ModelError(source, key, f'missing (arrays: {", ".join(archive.files)})')
                mean, directions = archive['mean'], archive['components']
                stddev = archive['stddev'] if 'stddev' in archive.files else None
                names = [str(v) for v in archive['keypoints']] if 'keypoints' in archive.files else None
        except (OSError, zipfile.BadZipFile) as error:
            raise ModelError(source, 'npz', f'not a readable .npz archive: {error}') from None
        except ValueError as error:
            raise ModelError(source, 'npz', f'unreadable array (object arrays are never loaded): {error}') from None
    else:
        data = _loadmat(path)
        for key in (mean_key, basis_key):
            if key not in data:
                raise ModelError(source, key, 'missing')
        mean = _stacked_rows(data[mean_key], source, mean_key)
        if mean.shape[0] != 1:
            raise ModelError(source, mean_key, f'expected a 3 x N mean, got {np.shape(data[mean_key])}')
        mean = mean[0]
        directions = _stacked_rows(data[basis_key], source, basis_key)
        if 'skel' in data:
            names, edges = _skeleton(data['skel'], mean.shape[0], source)
    if not (np.isfinite(scale) and scale > 0):
        raise ModelError(source, 'scale', f'must be > 0, got {scale}')
    transform = scale * _axes_matrix(axes, source).T
    mean = np.asarray(mean, dtype=float) @ transform
    directions = np.asarray(directions, dtype=float) @ transform
    return model_from_pca(mean, directions, name=name or path.stem, units=units, keypoint_names=names,
                          edges=edges, scales=stddev, source=source,
                          description=f'converted from {source}: mean and signed principal directions (footnote 4)')


def _converted(source, name, units, keypoint_names, shapes, edges, description, shape_names) -> BasisModel:
    fields = _validated_fields(name, units, list(keypoint_names), np.asarray(shapes, dtype=float), list(edges),
                               description, list(shape_names), source)
    return BasisModel(**fields)


# ---------------------------------------------------------------------------------- summary
def model_summary(model: BasisModel) -> dict:
    """Facts about a model for `shape-model info`: sizes, extents, identifiability."""
    extents = np.ptp(model.shapes, axis=1)                         # (K, 3) per-shape bounding box
    overall = np.ptp(model.shapes.reshape(-1, 3), axis=0)
    needed = minimum_visible_keypoints(model.num_shapes)
    return {
        'name': model.name,
        'units': model.units,
        'description': model.description,
        'num_shapes': model.num_shapes,
        'num_keypoints': model.num_keypoints,
        'keypoints': list(model.keypoint_names),
        'shape_names': list(model.shape_names),
        'edges': [list(edge) for edge in model.edges],
        'bounding_box_size': overall.tolist(),
        'shape_bounding_box_sizes': extents.tolist(),
        'min_visible_keypoints': needed,
        'determined_with_all_visible': bool(model.num_keypoints >= needed),
        'basis_rank': int(np.linalg.matrix_rank(model.shapes.reshape(model.num_shapes, -1))),
    }


def format_summary(summary: dict) -> str:
    units = summary['units']
    lines = [f'name:       {summary["name"]}',
             f'units:      {units}',
             f'shapes:     K = {summary["num_shapes"]} (rank {summary["basis_rank"]})',
             f'keypoints:  N = {summary["num_keypoints"]} (eq. (11) needs >= {summary["min_visible_keypoints"]} '
             f'visible{"" if summary["determined_with_all_visible"] else ": NOT met even with all visible"})',
             'bounding box (x, y, z) over all shapes: '
             + ' x '.join(f'{v:.3f}' for v in summary['bounding_box_size']) + f' {units}']
    if summary['description']:
        lines.insert(1, f'about:      {summary["description"]}')
    width = max([len(n) for n in summary['shape_names']] + [5])
    lines.append('shapes (bounding box x, y, z):')
    for k, size in enumerate(summary['shape_bounding_box_sizes']):
        label = summary['shape_names'][k] if summary['shape_names'] else f'#{k}'
        lines.append(f'  {k:3d} {label:<{width}}  ' + ' x '.join(f'{v:.3f}' for v in size))
    lines.append('keypoints:')
    lines += [f'  {i:3d} {name}' for i, name in enumerate(summary['keypoints'])]
    names = summary['keypoints']
    lines.append(f'edges: {len(summary["edges"])}')
    lines += [f'  {i:3d} - {j:<3d} {names[i]} - {names[j]}' for i, j in summary['edges']]
    return '\n'.join(lines)


def mirror_pairs(keypoint_names) -> list[tuple[int, int]]:
    """(left index, right index) for every keypoint named left_X that has a right_X."""
    index = {name: i for i, name in enumerate(keypoint_names)}
    return [(i, index['right_' + name[len('left_'):]]) for i, name in enumerate(keypoint_names)
            if name.startswith('left_') and 'right_' + name[len('left_'):] in index]


def mirror_permutation(keypoint_names) -> np.ndarray:
    """The keypoint permutation that swaps every left_X with its right_X (others stay)."""
    permutation = np.arange(len(keypoint_names))
    for left, right in mirror_pairs(keypoint_names):
        permutation[left], permutation[right] = right, left
    return permutation


def mirrored_shape(shape, keypoint_names) -> np.ndarray:
    """The mirror image of a shape through the model's x-z plane (y -> -y), relabelled so that
    left keypoints stay left: a symmetric shape equals its mirrored shape."""
    mirrored = np.asarray(shape, dtype=float)[mirror_permutation(keypoint_names)].copy()
    mirrored[:, 1] *= -1.0
    return mirrored


__all__ = ['BasisModel', 'ModelError', 'UNITS', 'load_model', 'save_model', 'model_to_yaml',
           'model_from_zhou_dictionary', 'model_from_pca', 'model_from_pca_file', 'model_summary',
           'format_summary', 'mirror_pairs', 'mirror_permutation', 'mirrored_shape']

"""Basis model files: formats, validation errors, converters, and the shipped models."""
from __future__ import annotations

import json
import runpy
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import yaml

from shape_estimator.cli import model as model_cli
from shape_estimator.models import (BasisModel, ModelError, load_model, mirror_pairs, mirrored_shape,
                                    model_from_pca, model_from_pca_file, model_from_zhou_dictionary, model_to_yaml,
                                    save_model)

REPOSITORY = Path(__file__).resolve().parent.parent
CAR = REPOSITORY / 'config' / 'models' / 'car.yaml'
HUMAN = REPOSITORY / 'config' / 'models' / 'human.yaml'


def small_model(**changes) -> BasisModel:
    rng = np.random.default_rng(3)
    fields = dict(name='box', units='m', keypoint_names=('left_a', 'right_a', 'top', 'bottom'),
                  shapes=rng.normal(size=(3, 4, 3)), edges=((0, 1), (2, 3)), description='a test: "quoted"\nline 2',
                  shape_names=('one', 'two', 'three'))
    fields.update(changes)
    return BasisModel(**fields)


def write_yaml(tmp_path, mapping, name='broken.yaml') -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(mapping), encoding='utf-8')
    return path


def valid_mapping() -> dict:
    model = small_model()
    return dict(name=model.name, units=model.units, keypoints=list(model.keypoint_names),
                shapes=model.shapes.tolist(), edges=[list(e) for e in model.edges])


# ------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize('suffix', ['.yaml', '.yml', '.npz'])
def test_round_trip_is_exact(tmp_path, suffix):
    model = small_model(shapes=np.random.default_rng(0).normal(size=(3, 4, 3)) * 1e-6)   # tiny floats
    path = tmp_path / f'model{suffix}'
    save_model(model, path)
    loaded = load_model(path)
    assert loaded == model
    assert np.array_equal(loaded.shapes, model.shapes)       # bit-exact, not approximately
    assert loaded.description == 'a test: "quoted"\nline 2'
    assert not loaded.shapes.flags.writeable


def test_npz_has_no_object_arrays(tmp_path):
    path = tmp_path / 'model.npz'
    save_model(small_model(), path)
    with np.load(path, allow_pickle=False) as archive:
        assert {k: archive[k].dtype.kind for k in archive.files} == {
            'name': 'U', 'units': 'U', 'keypoints': 'U', 'shapes': 'f', 'edges': 'i',
            'description': 'U', 'shape_names': 'U'}


def test_model_without_optional_fields_round_trips(tmp_path):
    model = BasisModel(name='plain', units='unitless', keypoint_names=('a', 'b', 'c'),
                       shapes=np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]]))
    for suffix in ('.yaml', '.npz'):
        save_model(model, tmp_path / f'plain{suffix}')
        assert load_model(tmp_path / f'plain{suffix}') == model


def test_yaml_is_readable_by_plain_safe_load():
    model = small_model()
    mapping = yaml.safe_load(model_to_yaml(model))
    assert mapping['keypoints'] == list(model.keypoint_names)
    assert np.array_equal(np.array(mapping['shapes']), model.shapes)
    assert mapping['edges'] == [[0, 1], [2, 3]]


def test_mean_shape_and_sizes():
    model = small_model()
    assert (model.num_shapes, model.num_keypoints) == (3, 4)
    assert np.allclose(model.mean_shape(), model.shapes.sum(axis=0) / 3)


# ------------------------------------------------------------------------------ broken files
def _broken(change):
    mapping = valid_mapping()
    change(mapping)
    return mapping


BROKEN = {
    'missing key': (lambda m: m.pop('units'), 'units', 'missing required key'),
    'unknown key': (lambda m: m.update(shapse=[]), 'shapse', 'unknown key'),
    'too few points': (lambda m: m['shapes'][2].pop(), 'shapes[2]', 'expected 4 points, got 3'),
    'point of two numbers': (lambda m: m['shapes'][1].__setitem__(3, [1.0, 2.0]), 'shapes[1][3]', 'expected [x, y, z]'),
    'string coordinate': (lambda m: m['shapes'][0].__setitem__(1, ['a', 0, 0]), 'shapes[0][1]', 'expected [x, y, z]'),
    'NaN': (lambda m: m['shapes'][1][2].__setitem__(0, float('nan')), 'shapes[1][2]', 'not finite'),
    'infinity': (lambda m: m['shapes'][0][0].__setitem__(2, float('inf')), 'shapes[0][0]', 'not finite'),
    'K = 0': (lambda m: m.update(shapes=[]), 'shapes', 'K >= 1'),
    'too few keypoints': (lambda m: m.update(keypoints=['a', 'b'], shapes=[[[0, 0, 0], [1, 0, 0]]], edges=[]),
                          'keypoints', 'at least 3 keypoints, got 2'),
    'duplicate names': (lambda m: m['keypoints'].__setitem__(3, 'top'), 'keypoints[3]', "duplicate name 'top'"),
    'name not a string': (lambda m: m['keypoints'].__setitem__(0, 7), 'keypoints[0]', 'expected a string'),
    'degenerate shape': (lambda m: m['shapes'].__setitem__(1, [[1.0, 2.0, 3.0]] * 4), 'shapes[1]', 'degenerate'),
    'identical shapes': (lambda m: m['shapes'].__setitem__(2, m['shapes'][0]), 'shapes[2]', 'identical to shapes[0]'),
    'edge index out of range': (lambda m: m['edges'].append([1, 4]), 'edges[2]', 'index 4 out of range for 4'),
    'edge to itself': (lambda m: m['edges'].append([2, 2]), 'edges[2]', 'to itself'),
    'edge not a pair': (lambda m: m['edges'].append([0, 1, 2]), 'edges[2]', 'pair of keypoint indices'),
    'bad units': (lambda m: m.update(units='furlong'), 'units', 'expected one of'),
    'empty name': (lambda m: m.update(name=' '), 'name', 'is empty'),
    'shape names count': (lambda m: m.update(shape_names=['a']), 'shape_names', 'expected 3 names'),
}


@pytest.mark.parametrize('case', sorted(BROKEN))
def test_broken_yaml_names_file_and_field(tmp_path, case):
    change, field, text = BROKEN[case]
    path = write_yaml(tmp_path, _broken(change))
    with pytest.raises(ModelError) as caught:
        load_model(path)
    assert caught.value.field == field
    assert str(caught.value).startswith(f'broken.yaml: {field}: ')
    assert text in str(caught.value)


def test_not_a_mapping(tmp_path):
    path = tmp_path / 'list.yaml'
    path.write_text('- 1\n- 2\n')
    with pytest.raises(ModelError, match=r'^list\.yaml: top level: expected a mapping'):
        load_model(path)


def test_unreadable_yaml(tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text('name: car\nshapes: [[1, 2\n')
    with pytest.raises(ModelError, match=r'^bad\.yaml: yaml: cannot parse'):
        load_model(path)


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(ModelError, match=r'^nothere\.yaml: file: no such file'):
        load_model(tmp_path / 'nothere.yaml')
    (tmp_path / 'model.txt').write_text('name: x')
    with pytest.raises(ModelError, match=r"^model\.txt: file: unknown extension '.txt'"):
        load_model(tmp_path / 'model.txt')


def test_npz_with_an_object_array_is_refused(tmp_path):
    arrays = {k: v for k, v in np.load(_saved_npz(tmp_path), allow_pickle=False).items()}
    arrays['keypoints'] = np.array(['left_a', 'right_a', 'top', 'bottom'], dtype=object)
    path = tmp_path / 'pickled.npz'
    np.savez(path, **arrays)
    with pytest.raises(ModelError, match=r'^pickled\.npz: keypoints: stored as an object array'):
        load_model(path)


def test_npz_with_wrong_shape_array(tmp_path):
    arrays = {k: v for k, v in np.load(_saved_npz(tmp_path), allow_pickle=False).items()}
    arrays['shapes'] = arrays['shapes'][:, :3]
    path = tmp_path / 'short.npz'
    np.savez(path, **arrays)
    with pytest.raises(ModelError, match=r'^short\.npz: shapes: expected an array of shape \(K, 4, 3\), got \(3, 3, 3\)'):
        load_model(path)


def test_npz_that_is_not_a_zip(tmp_path):
    path = tmp_path / 'junk.npz'
    path.write_bytes(b'not a zip archive at all')
    with pytest.raises(ModelError, match=r'^junk\.npz: npz: not a readable'):
        load_model(path)


def _saved_npz(tmp_path) -> Path:
    path = tmp_path / 'good.npz'
    save_model(small_model(), path)
    return path


def test_constructor_validates_too():
    with pytest.raises(ModelError, match=r'^BasisModel: shapes\[0\]: expected 4 points, got 3'):
        small_model(shapes=[np.zeros((3, 3))])


# ------------------------------------------------------------------------------ converters
def _zhou_file(tmp_path, shapes, mean=None, with_skeleton=True) -> Path:
    """A small dictionary in Zhou et al.'s layout: B is 3K x N, basis k in rows 3k..3k+2."""
    data = {'B': np.concatenate([shape.T for shape in shapes])}
    if mean is not None:
        data['mu'] = mean.T
    if with_skeleton:
        tree = np.zeros(4, dtype=[('name', object), ('children', object)])
        for j, (name, children) in enumerate([('root', np.array([2.0, 3.0])), ('lhip', np.array([4.0])),
                                               ('rhip', np.zeros(0)), ('lknee', np.zeros(0))]):
            tree[j] = (name, children)
        data['skel'] = {'tree': tree}
    path = tmp_path / 'dict.mat'
    scipy.io.savemat(path, data)
    return path


def test_zhou_dictionary_round_trip(tmp_path):
    shapes = np.random.default_rng(1).normal(size=(3, 4, 3))
    path = _zhou_file(tmp_path, shapes)
    model = model_from_zhou_dictionary(path)
    assert np.allclose(model.shapes, shapes, atol=1e-15)
    assert model.keypoint_names == ('root', 'lhip', 'rhip', 'lknee')
    assert model.edges == ((0, 1), (0, 2), (1, 3))
    assert model.units == 'unitless' and model.name == 'dict'
    # and back to the MATLAB layout: rows 3k..3k+2 of B are shape k
    B = np.concatenate([s.T for s in model.shapes])
    assert np.allclose(B, scipy.io.loadmat(path)['B'])
    for suffix in ('.yaml', '.npz'):
        save_model(model, tmp_path / f'converted{suffix}')
        assert load_model(tmp_path / f'converted{suffix}') == model


def test_zhou_dictionary_with_mean_scale_and_axes(tmp_path):
    rng = np.random.default_rng(2)
    shapes, mean = rng.normal(size=(2, 4, 3)), rng.normal(size=(4, 3))
    path = _zhou_file(tmp_path, shapes, mean, with_skeleton=False)
    model = model_from_zhou_dictionary(path, include_mean=True, scale=0.5, axes='z,-x,-y', units='m', name='h')
    expected = 0.5 * np.stack([mean, *shapes])
    expected = np.stack([expected[..., 2], -expected[..., 0], -expected[..., 1]], axis=-1)
    assert np.allclose(model.shapes, expected)
    assert model.shape_names == ('mean', 'B0', 'B1')
    assert model.keypoint_names == ('kp0', 'kp1', 'kp2', 'kp3')


def test_zhou_dictionary_errors(tmp_path):
    path = tmp_path / 'bad.mat'
    scipy.io.savemat(path, {'B': np.zeros((4, 5))})
    with pytest.raises(ModelError, match=r'^bad\.mat: B: expected a 3K x N matrix'):
        model_from_zhou_dictionary(path)
    with pytest.raises(ModelError, match=r'^bad\.mat: D: missing'):
        model_from_zhou_dictionary(path, basis_key='D')
    path.write_bytes(b'garbage')
    with pytest.raises(ModelError, match=r'^bad\.mat: mat: not a readable MATLAB file'):
        model_from_zhou_dictionary(path)
    good = _zhou_file(tmp_path, np.random.default_rng(0).normal(size=(2, 4, 3)))
    with pytest.raises(ModelError, match=r'^dict\.mat: axes: expected three distinct'):
        model_from_zhou_dictionary(good, axes='x,x,z')


def test_pca_construction_follows_footnote_4():
    """mean + sum_j a_j D_j (a real) equals the NNSC combination with c_0 = 1 and
    c_j+ = max(a_j, 0), c_j- = max(-a_j, 0) on the shapes [mu, +D_1, -D_1, ...]."""
    rng = np.random.default_rng(5)
    mean, directions = rng.normal(size=(6, 3)), rng.normal(size=(2, 6, 3))
    model = model_from_pca(mean, directions, scales=[2.0, 0.5])
    assert model.num_shapes == 5
    assert model.shape_names == ('mean', '+pc1', '-pc1', '+pc2', '-pc2')
    scaled = directions * np.array([2.0, 0.5])[:, None, None]
    assert np.array_equal(model.shapes[1], scaled[0]) and np.array_equal(model.shapes[2], -scaled[0])
    a = np.array([-0.7, 1.3])
    c = np.array([1.0, max(a[0], 0), max(-a[0], 0), max(a[1], 0), max(-a[1], 0)])
    assert np.allclose(np.tensordot(c, model.shapes, axes=1), mean + np.tensordot(a, scaled, axes=1))


def test_pca_file_round_trip(tmp_path):
    rng = np.random.default_rng(6)
    mean, directions, stddev = rng.normal(size=(5, 3)), rng.normal(size=(3, 5, 3)), np.array([3.0, 2.0, 1.0])
    path = tmp_path / 'pca.npz'
    np.savez(path, mean=mean, components=directions, stddev=stddev, keypoints=np.array([f'j{i}' for i in range(5)]))
    model = model_from_pca_file(path)
    assert model.keypoint_names == ('j0', 'j1', 'j2', 'j3', 'j4') and model.units == 'm'
    assert np.allclose(model.shapes[0], mean)
    assert np.allclose(model.shapes[1::2], directions * stddev[:, None, None])
    assert np.allclose(model.shapes[2::2], -directions * stddev[:, None, None])
    save_model(model, tmp_path / 'pca.yaml')
    assert load_model(tmp_path / 'pca.yaml') == model
    # the same from a MATLAB file in Zhou et al.'s layout (mu 3 x N, B 3J x N)
    mat = tmp_path / 'pca.mat'
    scipy.io.savemat(mat, {'mu': mean.T, 'B': np.concatenate([d.T for d in directions])})
    from_mat = model_from_pca_file(mat)
    assert np.allclose(from_mat.shapes[0], mean) and np.allclose(from_mat.shapes[1::2], directions)


def test_pca_errors():
    with pytest.raises(ModelError, match=r'^pca: directions: expected \(J, 4, 3\)'):
        model_from_pca(np.ones((4, 3)), np.ones((2, 5, 3)))
    rng = np.random.default_rng(0)
    translation_only = np.tile([1.0, 0.0, 0.0], (4, 1))[None]   # moves every keypoint the same way
    with pytest.raises(ModelError, match=r'^pca: shapes\[1\]: degenerate shape'):
        model_from_pca(rng.normal(size=(4, 3)), translation_only)


# ------------------------------------------------------------------------------ command line
def test_cli_info_and_convert(tmp_path, capsys):
    assert model_cli.main(['info', str(CAR)]) == 0
    out = capsys.readouterr().out
    assert 'K = 12' in out and 'N = 26' in out and 'left_front_wheel' in out and 'pickup' in out
    assert model_cli.main(['info', '--json', str(HUMAN)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['num_keypoints'] == 17 and summary['units'] == 'm' and len(summary['edges']) == 16

    shapes = np.random.default_rng(1).normal(size=(3, 4, 3))
    mat = _zhou_file(tmp_path, shapes)
    out_path = tmp_path / 'z.npz'
    assert model_cli.main(['convert', 'zhou', str(mat), str(out_path), '--scale', '2']) == 0
    assert np.allclose(load_model(out_path).shapes, 2 * shapes)
    assert model_cli.main(['convert', 'model', str(out_path), str(tmp_path / 'z.yaml')]) == 0
    assert load_model(tmp_path / 'z.yaml') == load_model(out_path)
    capsys.readouterr()
    assert model_cli.main(['info', str(tmp_path / 'missing.yaml')]) == 2
    assert 'missing.yaml: file: no such file' in capsys.readouterr().err


# ------------------------------------------------------------------------------ shipped models
def test_shipped_files_are_what_the_build_script_makes():
    build_models = runpy.run_path(str(REPOSITORY / 'scripts' / 'build_models.py'), run_name='build_models')
    assert CAR.read_text() == model_to_yaml(build_models['build_car']())
    assert HUMAN.read_text() == model_to_yaml(build_models['build_human']())


def _keypoints(model, name):
    return model.shapes[:, model.keypoint_names.index(name)]


def test_car_model_is_metric_and_plausible():
    car = load_model(CAR)
    assert car.units == 'm' and car.num_shapes >= 10 and car.num_keypoints >= 20
    assert len(set(car.shape_names)) == car.num_shapes
    body = [i for i, name in enumerate(car.keypoint_names) if 'mirror' not in name]
    for k, shape in enumerate(car.shapes):
        label = car.shape_names[k]
        length = np.ptp(shape[:, 0])
        body_width = np.ptp(shape[body, 1])
        height = shape[:, 2].max()
        mirror_span = np.ptp(shape[:, 1])
        assert 3.5 <= length <= 6.0, label
        assert 1.4 <= body_width <= 2.1 and body_width < mirror_span <= 2.5, label
        assert 1.2 <= height <= 2.2, label
        assert shape[:, 2].min() > 0.2, label                          # nothing below the axles
        # origin at the centre of the footprint: bumpers at +-L/2, symmetric in y
        assert abs(shape[:, 0].max() + shape[:, 0].min()) < 1e-9, label
        front = _keypoints(car, 'left_front_wheel')[k]
        rear = _keypoints(car, 'left_rear_wheel')[k]
        assert 2.3 <= front[0] - rear[0] <= 3.8, label                 # wheelbase
        assert 0.25 <= front[2] <= 0.45 and front[2] == rear[2], label  # wheel radius
        assert _keypoints(car, 'left_windshield_top')[k][2] == height  # roof corners on the roof
        assert _keypoints(car, 'left_headlight_outer')[k][0] > front[0] > 0 > rear[0]


def test_human_model_is_metric_and_plausible():
    human = load_model(HUMAN)
    assert human.units == 'm' and 15 <= human.num_keypoints <= 17 and human.num_shapes >= 6
    for k, shape in enumerate(human.shapes):
        label = human.shape_names[k]
        assert shape[:, 2].min() > 0, label                            # above the floor
        assert 1.0 <= shape[:, 2].max() <= 2.0 or 'sitting' in label, label
        assert np.allclose(_keypoints(human, 'pelvis')[k][:2], 0.0), label   # origin below the pelvis
        # bones keep their lengths in every pose of the same body
        thigh = np.linalg.norm(_keypoints(human, 'left_hip')[k] - _keypoints(human, 'left_knee')[k])
        assert 0.25 <= thigh <= 0.50, label
    standing = human.shape_names.index('standing_average')
    walking = human.shape_names.index('walking_left_average')
    for joint_a, joint_b in (('left_hip', 'left_knee'), ('right_knee', 'right_ankle'), ('left_elbow', 'left_wrist')):
        lengths = [np.linalg.norm(_keypoints(human, joint_a)[k] - _keypoints(human, joint_b)[k]) for k in (standing, walking)]
        assert abs(lengths[0] - lengths[1]) < 2e-4
    assert 1.74 <= human.shapes[standing][:, 2].max() <= 1.76


@pytest.mark.parametrize('path', [CAR, HUMAN], ids=['car', 'human'])
def test_left_right_symmetry(path):
    """Every left_X is right_X with y negated: each shape is its own mirror image, or (for the
    asymmetric human poses) the mirror image of another shape of the model."""
    model = load_model(path)
    pairs = mirror_pairs(model.keypoint_names)
    sided = [n for n in model.keypoint_names if n.startswith(('left_', 'right_'))]
    assert len(pairs) * 2 == len(sided) and pairs
    centre = [i for i, n in enumerate(model.keypoint_names) if not n.startswith(('left_', 'right_'))]
    for k, shape in enumerate(model.shapes):
        left, right = shape[[p[0] for p in pairs]], shape[[p[1] for p in pairs]]
        assert np.all(left[:, 1] > 0) and np.all(right[:, 1] < 0)
        distances = [np.abs(mirrored_shape(shape, model.keypoint_names) - other).max() for other in model.shapes]
        assert min(distances) < 1e-9, model.shape_names[k]
        if distances[k] < 1e-9:
            assert np.allclose(left, right * [1, -1, 1])
            assert np.allclose(shape[centre, 1], 0.0)
    if path == CAR:
        assert all(np.abs(mirrored_shape(s, model.keypoint_names) - s).max() == 0 for s in model.shapes)

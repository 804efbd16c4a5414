#!/usr/bin/env python3
"""Build the shipped basis models config/models/car.yaml and config/models/human.yaml.

    python scripts/build_models.py            # (re)write both files
    python scripts/build_models.py --check    # exit 1 if a file differs from what this builds

Everything is derived from the dimensions stated below (metres), so the files are exactly
reproducible and anyone can add a shape by adding a row. Coordinates are rounded to 0.1 mm.

Model frame (both models): REP-103, x forward, y left, z up, metres; z = 0 is the ground.
  car:   origin at the centre of the footprint on the ground: x midway between the front and
         rear bumper faces, y on the centre plane, z = 0 at the ground.
  human: origin on the ground (the floor under the feet) directly below the pelvis (the
         midpoint of the hip joint centres); x is the facing direction.
Mirror pairs are named left_X / right_X: the left point is the right point with y negated
(the human model's asymmetric poses come in mirrored pairs).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY))

from shape_estimator.models import BasisModel, mirrored_shape, model_to_yaml  # noqa: E402

DECIMALS = 4   # 0.1 mm


# ====================================================================================== car
@dataclass(frozen=True)
class Vehicle:
    """Exterior dimensions of one representative vehicle of a class (metres).

    length/width/height: overall body (width without mirrors, height to the roof, no rails);
    wheelbase, front_overhang (front bumper face to the front axle), wheel_radius (= axle
    height), track (distance between the left and right wheel centres);
    hood_length: front bumper face to the windshield base (horizontal), cowl_height: height
    of the windshield base; windshield_run: horizontal length of the windshield;
    deck_length: rear bumper face to the bottom of the rear window (a sedan's boot, a pickup's
    bed, a hatchback's near-vertical tailgate), deck_height: height of the rear window's
    bottom edge, rear_window_run: its horizontal length; roof_width: width of the roof (and of
    the tops of both windows: tumblehome); headlight_height, taillight_height: light centres;
    light_width: width of one light; mirror_reach: how far a mirror sticks out of the body.
    """

    name: str
    length: float
    width: float
    height: float
    wheelbase: float
    front_overhang: float
    wheel_radius: float
    track: float
    hood_length: float
    cowl_height: float
    windshield_run: float
    deck_length: float
    deck_height: float
    rear_window_run: float
    roof_width: float
    headlight_height: float
    taillight_height: float
    light_width: float
    mirror_reach: float
    note: str


# Dimensions are typical of current vehicles of each class (rounded; no particular model).
VEHICLES = (
    #        name        L     W     H    wheelb f_ovh  r_whl track  hood  cowl  ws_run deck  deck_h rw_run roof_w hl_h  tl_h  light mirror
    Vehicle('compact',   3.60, 1.64, 1.50, 2.40, 0.62, 0.29, 1.40, 0.70, 0.90, 0.75, 0.12, 0.95, 0.35, 1.22, 0.75, 0.90, 0.30, 0.10,
            'city car, short hood, near-vertical tailgate'),
    Vehicle('hatchback', 4.28, 1.79, 1.46, 2.63, 0.88, 0.32, 1.54, 0.95, 0.95, 0.80, 0.15, 0.98, 0.50, 1.32, 0.78, 0.95, 0.35, 0.11,
            'C-segment five-door hatchback'),
    Vehicle('sedan',     4.85, 1.84, 1.45, 2.82, 0.97, 0.33, 1.58, 1.25, 0.98, 0.80, 0.95, 1.05, 0.60, 1.36, 0.75, 0.98, 0.38, 0.11,
            'D-segment four-door sedan with a boot'),
    Vehicle('executive', 5.18, 1.92, 1.50, 3.11, 0.95, 0.35, 1.64, 1.35, 1.00, 0.85, 1.05, 1.08, 0.60, 1.42, 0.76, 1.00, 0.40, 0.12,
            'full-size (F-segment) sedan'),
    Vehicle('estate',    4.77, 1.83, 1.51, 2.79, 0.92, 0.33, 1.57, 1.20, 0.98, 0.80, 0.12, 1.00, 0.45, 1.36, 0.76, 0.98, 0.38, 0.11,
            'estate / station wagon, long roof'),
    Vehicle('coupe',     4.64, 1.85, 1.38, 2.81, 0.82, 0.33, 1.58, 1.30, 0.95, 0.85, 0.80, 1.00, 0.80, 1.30, 0.72, 0.95, 0.40, 0.11,
            'two-door coupe, sloping rear window'),
    Vehicle('sports',    4.38, 1.90, 1.22, 2.48, 0.95, 0.33, 1.62, 1.45, 0.85, 0.85, 0.40, 0.95, 0.95, 1.30, 0.70, 0.90, 0.40, 0.10,
            'low two-seat sports car, fastback'),
    Vehicle('crossover', 4.40, 1.82, 1.62, 2.64, 0.88, 0.35, 1.56, 0.95, 1.05, 0.80, 0.15, 1.10, 0.40, 1.38, 0.85, 1.05, 0.36, 0.12,
            'compact crossover / small SUV'),
    Vehicle('suv',       4.92, 1.97, 1.75, 2.97, 0.90, 0.38, 1.68, 1.10, 1.15, 0.75, 0.12, 1.20, 0.30, 1.50, 0.95, 1.15, 0.38, 0.13,
            'mid-size SUV, upright tailgate'),
    Vehicle('minivan',   5.17, 1.99, 1.78, 3.03, 1.00, 0.36, 1.72, 0.95, 1.05, 1.05, 0.10, 1.10, 0.30, 1.55, 0.90, 1.10, 0.38, 0.13,
            'minivan / MPV, long steep windshield'),
    Vehicle('van',       5.20, 2.00, 2.05, 3.30, 0.95, 0.35, 1.74, 0.75, 1.15, 0.55, 0.03, 1.15, 0.03, 1.70, 0.95, 0.75, 0.30, 0.20,
            'medium panel van, vertical rear doors with windows'),
    Vehicle('pickup',    5.89, 2.03, 1.96, 3.68, 0.98, 0.40, 1.74, 1.45, 1.25, 0.70, 1.85, 1.45, 0.05, 1.62, 1.05, 1.10, 0.30, 0.18,
            'full-size crew-cab pickup; the rear window is the back window of the cab'),
)

# Keypoints of one side; each exists as left_<name> (y > 0) and right_<name> (y < 0).
CAR_SIDE_KEYPOINTS = (
    'front_wheel',          # centre of the front wheel: x = front axle, y = track/2, z = wheel radius
    'rear_wheel',           # centre of the rear wheel: x = front axle - wheelbase
    'front_bumper_corner',  # bumper face, x = L/2, y = W/2 - 0.20 (corner radius), z = wheel radius + 0.05
    'rear_bumper_corner',   # x = -L/2, otherwise as the front one
    'headlight_outer',      # x = L/2 - 0.20, y = W/2 - 0.08, z = headlight height
    'headlight_inner',      # x = L/2 - 0.05, y = W/2 - 0.08 - light width, z = headlight height
    'taillight_outer',      # x = -L/2 + 0.15, y = W/2 - 0.06, z = taillight height
    'taillight_inner',      # x = -L/2 + 0.03, y = W/2 - 0.06 - light width, z = taillight height
    'mirror',               # tip of the side mirror: x = windshield base - 0.15, y = W/2 + reach, z = cowl + 0.12
    'windshield_bottom',    # x = L/2 - hood length, y = W/2 - 0.12, z = cowl height
    'windshield_top',       # = front roof corner: x = windshield base - windshield run, y = roof width/2, z = H
    'rear_window_top',      # = rear roof corner: x = rear window bottom + run, y = roof width/2, z = H
    'rear_window_bottom',   # x = -L/2 + deck length, y = W/2 - 0.12, z = deck height
)


def car_keypoint_names() -> tuple[str, ...]:
    return tuple(f'{side}_{name}' for name in CAR_SIDE_KEYPOINTS for side in ('left', 'right'))


def car_side_points(v: Vehicle) -> dict:
    """The left-side point (y > 0) of every keypoint, as stated in CAR_SIDE_KEYPOINTS."""
    front, rear = v.length / 2, -v.length / 2
    half = v.width / 2
    front_axle = front - v.front_overhang
    windshield_base = front - v.hood_length
    rear_window_base = rear + v.deck_length
    return {
        'front_wheel': (front_axle, v.track / 2, v.wheel_radius),
        'rear_wheel': (front_axle - v.wheelbase, v.track / 2, v.wheel_radius),
        'front_bumper_corner': (front, half - 0.20, v.wheel_radius + 0.05),
        'rear_bumper_corner': (rear, half - 0.20, v.wheel_radius + 0.05),
        'headlight_outer': (front - 0.20, half - 0.08, v.headlight_height),
        'headlight_inner': (front - 0.05, half - 0.08 - v.light_width, v.headlight_height),
        'taillight_outer': (rear + 0.15, half - 0.06, v.taillight_height),
        'taillight_inner': (rear + 0.03, half - 0.06 - v.light_width, v.taillight_height),
        'mirror': (windshield_base - 0.15, half + v.mirror_reach, v.cowl_height + 0.12),
        'windshield_bottom': (windshield_base, half - 0.12, v.cowl_height),
        'windshield_top': (windshield_base - v.windshield_run, v.roof_width / 2, v.height),
        'rear_window_top': (rear_window_base + v.rear_window_run, v.roof_width / 2, v.height),
        'rear_window_bottom': (rear_window_base, half - 0.12, v.deck_height),
    }


def check_vehicle(v: Vehicle) -> None:
    """Stop on dimensions that cannot describe a car (so that a typo is caught here)."""
    points = car_side_points(v)
    roof_length = points['windshield_top'][0] - points['rear_window_top'][0]
    rear_overhang = v.length - v.wheelbase - v.front_overhang
    problems = [text for ok, text in (
        (roof_length > 0.2, f'roof length {roof_length:.2f} m'),
        (rear_overhang > 0.3, f'rear overhang {rear_overhang:.2f} m'),
        (v.track < v.width - 0.1, f'track {v.track} m too close to the width {v.width} m'),
        (v.roof_width < v.width, 'roof wider than the body'),
        (max(v.cowl_height, v.deck_height, v.headlight_height, v.taillight_height) < v.height - 0.1,
         'a window or light above the roof'),
    ) if not ok]
    if problems:
        raise SystemExit(f'vehicle {v.name}: ' + '; '.join(problems))


def car_edges(names) -> tuple[tuple[int, int], ...]:
    index = {name: i for i, name in enumerate(names)}
    side_chains = (
        ('front_bumper_corner', 'front_wheel', 'rear_wheel', 'rear_bumper_corner'),   # sill line
        ('front_bumper_corner', 'headlight_outer', 'windshield_bottom', 'windshield_top',
         'rear_window_top', 'rear_window_bottom', 'taillight_outer', 'rear_bumper_corner'),  # profile
        ('headlight_outer', 'headlight_inner'),
        ('taillight_outer', 'taillight_inner'),
        ('windshield_bottom', 'mirror'),
    )
    across = ('front_bumper_corner', 'headlight_inner', 'windshield_bottom', 'windshield_top',
              'rear_window_top', 'rear_window_bottom', 'taillight_inner', 'rear_bumper_corner',
              'front_wheel', 'rear_wheel')
    edges = []
    for side in ('left', 'right'):
        for chain in side_chains:
            edges += [(index[f'{side}_{a}'], index[f'{side}_{b}']) for a, b in zip(chain, chain[1:])]
    edges += [(index[f'left_{name}'], index[f'right_{name}']) for name in across]
    return tuple(edges)


def build_car() -> BasisModel:
    names = car_keypoint_names()
    shapes = []
    for vehicle in VEHICLES:
        check_vehicle(vehicle)
        side = car_side_points(vehicle)
        shape = []
        for name in names:
            part, _, keypoint = name.partition('_')
            x, y, z = side[keypoint]
            shape.append((x, y if part == 'left' else -y, z))
        shapes.append(shape)
    description = ('Exemplar vehicles (' + ', '.join(v.name for v in VEHICLES) + ') on 26 semantic '
                   'keypoints. Metres; REP-103 model frame: x forward, y left, z up; origin at the centre of '
                   'the footprint on the ground (x midway between the bumper faces). Built by '
                   'scripts/build_models.py from the dimensions stated there.')
    return BasisModel(name='car', units='m', keypoint_names=names, shapes=np.round(shapes, DECIMALS),
                      edges=car_edges(names), description=description,
                      shape_names=tuple(v.name for v in VEHICLES))


# ==================================================================================== human
HUMAN_KEYPOINTS = (
    'pelvis', 'left_hip', 'right_hip', 'left_knee', 'right_knee', 'left_ankle', 'right_ankle',
    'spine', 'thorax', 'nose', 'head_top',
    'left_shoulder', 'right_shoulder', 'left_elbow', 'right_elbow', 'left_wrist', 'right_wrist',
)
HUMAN_EDGES_BY_NAME = (
    ('pelvis', 'left_hip'), ('left_hip', 'left_knee'), ('left_knee', 'left_ankle'),
    ('pelvis', 'right_hip'), ('right_hip', 'right_knee'), ('right_knee', 'right_ankle'),
    ('pelvis', 'spine'), ('spine', 'thorax'), ('thorax', 'nose'), ('nose', 'head_top'),
    ('thorax', 'left_shoulder'), ('left_shoulder', 'left_elbow'), ('left_elbow', 'left_wrist'),
    ('thorax', 'right_shoulder'), ('right_shoulder', 'right_elbow'), ('right_elbow', 'right_wrist'),
)


@dataclass(frozen=True)
class Body:
    """Body proportions as fractions of the stature H (heights above the floor, standing).

    Adult defaults are the segment proportions of Drillis and Contini as tabulated by Winter,
    Biomechanics and Motor Control of Human Movement (fig. 4.1): shoulder 0.818 H, elbow
    0.630 H, wrist 0.485 H, hip 0.530 H, knee 0.285 H, ankle 0.039 H, chin 0.870 H,
    shoulder width 0.259 H. Joint centres lie inside the body outline, so the shoulder joints
    are taken 0.85 x shoulder width apart and the hip joints 0.115 H apart (about 0.6 x the hip
    width 0.191 H). Spine: 0.40 of the way from the hips to the shoulders; nose: 0.035 H in
    front of the head axis at 0.91 H. The child has a larger head and shorter legs (about an
    eight-year-old: chin 0.84 H, hip 0.49 H).
    """

    name: str
    stature: float
    shoulder: float = 0.818
    elbow: float = 0.630
    wrist: float = 0.485
    hip: float = 0.530
    knee: float = 0.285
    ankle: float = 0.039
    nose: float = 0.910
    shoulder_width: float = 0.259
    hip_spacing: float = 0.115


BODIES = {
    'average': Body('average adult', 1.75),
    'tall': Body('tall broad adult', 1.90, shoulder_width=0.275),
    'short': Body('short slim adult', 1.58, shoulder_width=0.245, hip_spacing=0.120),
    'child': Body('child', 1.25, shoulder=0.790, elbow=0.610, wrist=0.475, hip=0.490, knee=0.265, ankle=0.040,
                  nose=0.885, shoulder_width=0.250, hip_spacing=0.110),
}


@dataclass(frozen=True)
class Pose:
    """Joint angles in degrees; positive flexion swings a limb forward (+x), in the sagittal
    plane of its side. knee/elbow: flexion of the lower segment relative to the upper one.
    trunk_lean: forward lean of the torso about the hips. The figure stands on its lower
    ankle: that ankle is at ankle height above the floor (for sitting: feet on the floor)."""

    name: str
    left_hip: float = 0.0
    right_hip: float = 0.0
    left_knee: float = 0.0
    right_knee: float = 0.0
    left_shoulder: float = 0.0
    right_shoulder: float = 0.0
    left_elbow: float = 0.0
    right_elbow: float = 0.0
    arm_abduction: float = 6.0     # arms hang slightly away from the body
    trunk_lean: float = 0.0


POSES = {
    'standing': Pose('standing, arms at the sides'),
    # Heel strike of the left foot: left thigh forward, right thigh back with the knee bent,
    # arms swinging against the legs.
    'walking_left': Pose('walking, left foot forward', left_hip=25.0, right_hip=-15.0, left_knee=5.0,
                         right_knee=30.0, left_shoulder=-20.0, right_shoulder=20.0, left_elbow=15.0,
                         right_elbow=30.0, trunk_lean=4.0),
    'sitting': Pose('sitting on a chair, hands on the thighs', left_hip=90.0, right_hip=90.0, left_knee=90.0,
                    right_knee=90.0, left_shoulder=10.0, right_shoulder=10.0, left_elbow=70.0,
                    right_elbow=70.0, arm_abduction=10.0, trunk_lean=5.0),
    'reaching': Pose('standing, both arms reaching forward', left_shoulder=80.0, right_shoulder=80.0,
                     left_elbow=15.0, right_elbow=15.0, arm_abduction=0.0, trunk_lean=8.0),
}

# (body, pose, mirrored): a mirrored entry is the mirror image (y -> -y, left <-> right) of the pose.
HUMAN_SHAPES = (
    ('average', 'standing', False), ('tall', 'standing', False), ('short', 'standing', False),
    ('child', 'standing', False), ('average', 'walking_left', False), ('average', 'walking_left', True),
    ('child', 'walking_left', False), ('child', 'walking_left', True), ('average', 'sitting', False),
    ('average', 'reaching', False),
)


def _swing(angle_deg: float) -> np.ndarray:
    """Unit vector of a limb hanging down (-z), swung forward by angle in the x-z plane."""
    angle = np.radians(angle_deg)
    return np.array([np.sin(angle), 0.0, -np.cos(angle)])


def human_points(body: Body, pose: Pose) -> dict:
    """Forward kinematics of the stick figure: segment lengths from the standing heights of
    ``body``, angles from ``pose``; pelvis above the origin; the lower ankle at ankle height."""
    h = body.stature
    thigh, shank = (body.hip - body.knee) * h, (body.knee - body.ankle) * h
    upper_arm, forearm = (body.shoulder - body.elbow) * h, (body.elbow - body.wrist) * h
    torso = (body.shoulder - body.hip) * h
    lean = np.radians(pose.trunk_lean)
    up = np.array([np.sin(lean), 0.0, np.cos(lean)])            # pelvis -> thorax direction
    points = {'pelvis': np.zeros(3)}
    for side, sign in (('left', 1.0), ('right', -1.0)):
        hip = np.array([0.0, sign * body.hip_spacing * h / 2, 0.0])
        hip_angle, knee_angle = getattr(pose, f'{side}_hip'), getattr(pose, f'{side}_knee')
        knee = hip + thigh * _swing(hip_angle)
        points[f'{side}_hip'], points[f'{side}_knee'] = hip, knee
        points[f'{side}_ankle'] = knee + shank * _swing(hip_angle - knee_angle)
    thorax = torso * up
    points['spine'] = 0.40 * thorax
    points['thorax'] = thorax
    head_axis = up
    head_forward = np.cross(np.array([0.0, 1.0, 0.0]), up)     # forward, perpendicular to the torso
    points['nose'] = thorax + (body.nose - body.shoulder) * h * head_axis + 0.035 * h * head_forward
    points['head_top'] = thorax + (1.0 - body.shoulder) * h * head_axis
    abduction = np.radians(pose.arm_abduction)
    for side, sign in (('left', 1.0), ('right', -1.0)):
        shoulder = thorax + np.array([0.0, sign * 0.85 * body.shoulder_width * h / 2, 0.0])
        # The arm hangs from the shoulder, swung forward about the torso's axis frame.
        swing_angle = getattr(pose, f'{side}_shoulder') + pose.trunk_lean
        upper = _swing(swing_angle) * np.cos(abduction) + np.array([0.0, sign * np.sin(abduction), 0.0])
        elbow = shoulder + upper_arm * upper
        lower = (_swing(swing_angle + getattr(pose, f'{side}_elbow')) * np.cos(abduction)
                 + np.array([0.0, sign * np.sin(abduction), 0.0]))
        points[f'{side}_shoulder'], points[f'{side}_elbow'] = shoulder, elbow
        points[f'{side}_wrist'] = elbow + forearm * lower
    lift = body.ankle * h - min(points['left_ankle'][2], points['right_ankle'][2])
    return {name: point + np.array([0.0, 0.0, lift]) for name, point in points.items()}


def build_human() -> BasisModel:
    names = HUMAN_KEYPOINTS
    shapes, shape_names = [], []
    for body_key, pose_key, mirrored in HUMAN_SHAPES:
        points = human_points(BODIES[body_key], POSES[pose_key])
        shape = np.array([points[name] for name in names])
        pose_name = pose_key
        if mirrored:
            shape = mirrored_shape(shape, names)
            pose_name = pose_key.replace('left', 'right')
        shapes.append(shape)
        shape_names.append(f'{pose_name}_{body_key}')
    index = {name: i for i, name in enumerate(names)}
    description = ('Human stick figures: ' + ', '.join(shape_names) + '. 17 joints, metres; REP-103 model '
                   'frame: x facing direction, y left, z up; origin on the floor below the pelvis (midpoint '
                   'of the hip joints). Built by scripts/build_models.py from anthropometric proportions.')
    return BasisModel(name='human', units='m', keypoint_names=names, shapes=np.round(shapes, DECIMALS),
                      edges=tuple((index[a], index[b]) for a, b in HUMAN_EDGES_BY_NAME),
                      description=description, shape_names=tuple(shape_names))


# ===================================================================================== main
BUILDERS = {'car': build_car, 'human': build_human}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--output-dir', default=str(REPOSITORY / 'config' / 'models'))
    parser.add_argument('--check', action='store_true', help='compare with the files instead of writing them')
    args = parser.parse_args(argv)
    status = 0
    for name, build in BUILDERS.items():
        path = Path(args.output_dir) / f'{name}.yaml'
        text = model_to_yaml(build())
        if args.check:
            same = path.is_file() and path.read_text(encoding='utf-8') == text
            print(f'{path}: {"up to date" if same else "DIFFERS from scripts/build_models.py"}')
            status |= 0 if same else 1
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding='utf-8')
            print(f'wrote {path}')
    return status


if __name__ == '__main__':
    sys.exit(main())

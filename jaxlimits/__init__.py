"""jaxlimits: differentiable rotational joint limits in quaternion space, in pure JAX.

Quaternions are ``(..., 4)`` arrays, scalar first ``(w, x, y, z)``; angles in radians.
"""

from ._gjk import AffineShape as AffineShape
from ._gjk import ConvexShape as ConvexShape
from ._gjk import EllipsoidShape as EllipsoidShape
from ._gjk import GJKInfo as GJKInfo
from ._gjk import MinkowskiSum as MinkowskiSum
from ._gjk import Polytope as Polytope
from ._gjk import project_convex as project_convex
from ._limits import ConvexHull as ConvexHull
from ._limits import Ellipsoid as Ellipsoid
from ._limits import EllipticCylinder as EllipticCylinder
from ._limits import EulerBox as EulerBox
from ._limits import Hinge as Hinge
from ._limits import JointLimit as JointLimit
from ._limits import SwingHull as SwingHull
from ._limits import SwingTwist as SwingTwist
from ._maps import axis_angle_to_quat as axis_angle_to_quat
from ._maps import euler_to_quat as euler_to_quat
from ._maps import expmap_to_quat as expmap_to_quat
from ._maps import expmap_to_qvec as expmap_to_qvec
from ._maps import mrp_to_quat as mrp_to_quat
from ._maps import quat_to_axis_angle as quat_to_axis_angle
from ._maps import quat_to_euler as quat_to_euler
from ._maps import quat_to_expmap as quat_to_expmap
from ._maps import quat_to_mrp as quat_to_mrp
from ._maps import quat_to_qvec as quat_to_qvec
from ._maps import qvec_to_expmap as qvec_to_expmap
from ._maps import qvec_to_quat as qvec_to_quat
from ._projection import default_steps as default_steps
from ._projection import project_ellipse as project_ellipse
from ._projection import project_ellipse_warm as project_ellipse_warm
from ._projection import project_ellipsoid as project_ellipsoid
from ._projection import project_ellipsoid_warm as project_ellipsoid_warm
from ._projection import project_optimistix as project_optimistix
from ._projection import projection_stats as projection_stats
from ._quaternion import quat_angle as quat_angle
from ._quaternion import quat_canonical as quat_canonical
from ._quaternion import quat_conj as quat_conj
from ._quaternion import quat_from_xyzw as quat_from_xyzw
from ._quaternion import quat_identity as quat_identity
from ._quaternion import quat_mul as quat_mul
from ._quaternion import quat_normalize as quat_normalize
from ._quaternion import quat_rotate as quat_rotate
from ._quaternion import quat_to_xyzw as quat_to_xyzw
from ._swing_twist import clamp_angle as clamp_angle
from ._swing_twist import clamp_half_angle as clamp_half_angle
from ._swing_twist import swing_twist as swing_twist
from ._swing_twist import twist_swing as twist_swing

__version__ = "0.1.0"

"""The PILCO cart-pole swing-up as a gymnasium env (``mbrl/CartPoleSwingUp-v0``).

The setup follows Deisenroth & Rasmussen's PILCO cart-pole (PILCO 2011 and the
``pilco-matlab`` ``cartPole`` scenario): a cart of mass ``M = 0.5`` kg on a frictional track
(viscous friction ``b = 0.1`` N s/m on the cart) carries a pole of mass ``m = 0.5`` kg and
length ``l = 0.5`` m that swings freely about the pivot on the cart; gravity
``g = 9.82`` m/s^2. A horizontal force ``u`` in ``[-10, 10]`` N acts on the cart, held
constant (zero-order hold) for ``dt = 0.1`` s; an episode has 40 steps (4 s).

The pole is a **uniform rod** of full length ``l``: its centre of mass sits at ``l / 2`` from
the pivot, its moment of inertia about the pivot is ``m l^2 / 3`` and its tip is at
distance ``l`` from the pivot. This is the model ``pilco-matlab``'s ``dynamics_cp.m`` integrates
(the equations below are the same as its ``dz``), derived here from the Lagrangian.

Observation (float64, unbounded, ``[4]``): ``[x, x_dot, theta, theta_dot]`` with ``x`` the cart
position (m), ``theta`` the pole angle (rad) measured from **hanging down** (``theta = 0``
hangs down, ``theta = pi`` is upright), counter-clockwise positive, so that the tip is at
``(x + l sin(theta), -l cos(theta))`` relative to the track at the pivot height. ``theta``
is the raw, *unwrapped* angle (the Task marks observation dim 2 as an angle; models see its
sin/cos). PILCO's own state order is ``[x, x_dot, theta_dot, theta]``.

Action (float32, ``[1]``): the force ``u`` in newtons; actions outside ``[-max_force,
max_force]`` are clipped.

Equations of motion. With ``s = sin(theta)``, ``c = cos(theta)``, the pole's centre of mass at
``(x + (l/2) s, -(l/2) c)``, the kinetic and potential energies are::

    T = 1/2 (M + m) x_dot^2 + 1/2 m l c x_dot theta_dot + 1/6 m l^2 theta_dot^2
    V = -1/2 m g l c

and the Euler-Lagrange equations with the generalised force ``F = u - b x_dot`` on ``x`` are::

    (M + m) x_ddot + 1/2 m l c theta_ddot - 1/2 m l s theta_dot^2 = F
    1/2 c x_ddot + 1/3 l theta_ddot + 1/2 g s = 0

Solved for the accelerations::

    x_ddot     = (2 m l theta_dot^2 s + 3 m g s c + 4 F) / (4 (M + m) - 3 m c^2)
    theta_ddot = -(3 m l theta_dot^2 s c + 6 (M + m) g s + 6 F c) / (l (4 (M + m) - 3 m c^2))

Without friction and force (``b = 0``, ``u = 0``) the energy ``E = T + V`` (see
:meth:`CartPoleSwingUpEnv.energy`) is conserved, which the tests use to check the integrator.

Integration: classical fourth-order Runge-Kutta with ``substeps`` (default 20, i.e. 5 ms)
steps per control step; the force is constant within a control step. Over a 4 s
frictionless, unforced episode of full swings the energy drifts by less than ``1e-6`` of
``m g l / 2`` (measured: 4e-7), and states stay within 4e-6 of a 400-substep reference under
random forces; one explicit Euler step per ``dt`` changes the energy by tens of per cent.

Reward (PILCO's saturating cost, as a reward in ``(0, 1]``)::

    r = exp(-d^2 / (2 * 0.25^2)),   d^2 = (x + l s)^2 + (l c + l)^2

``d`` being the distance of the pole tip of the *next* state from its upright target
``(0, l)`` (cart at the origin, pole up). ``info["tip_distance"]`` is ``d`` and
``info["is_success"]`` is true when ``d < 0.1`` m after each of the last 10 steps (so it can
first be true after step 10). The episode never terminates; the registered id truncates
after 40 steps.

Initial state: ``N(0, 0.1^2 I)`` over ``[x, x_dot, theta, theta_dot]``, i.e. hanging down
at rest with the PILCO ``cartPole`` scenario's noise (``mu0 = 0``,
``S0 = diag([0.1, 0.1, 0.1, 0.1]^2)``). ``reset(options={"state": s})`` starts from ``s``.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["DEFAULT_ENV", "ENV_ID", "CartPoleSwingUpEnv"]

#: The swing-up's gymnasium id (registered when ``torchrl_mbrl`` is imported).
ENV_ID = "mbrl/CartPoleSwingUp-v0"
#: The default env of PETS and PILCO (``PETS()``/``PILCO()`` and ``mbrl train pets|pilco``).
DEFAULT_ENV = ENV_ID


class CartPoleSwingUpEnv(gym.Env[np.ndarray, np.ndarray]):
    """PILCO's cart-pole swing-up (see the module docstring for the equations).

    Keyword Args:
        cart_mass (float): ``M`` in kg (default 0.5).
        pole_mass (float): ``m`` in kg (default 0.5).
        pole_length (float): full length ``l`` of the uniform pole in m (default 0.5).
        friction (float): viscous friction ``b`` on the cart in N s/m (default 0.1).
        gravity (float): ``g`` in m/s^2 (default 9.82).
        max_force (float): the action bound in N (default 10; 0 turns the force off).
        dt (float): control period in s (default 0.1).
        substeps (int): RK4 steps per control period (default 20).
        init_std (float): std of the Gaussian initial state around hanging down (default 0.1).
        cost_width (float): width of the saturating reward in m (default 0.25).
        success_radius (float): tip distance for ``info["is_success"]`` in m (default 0.1).
        success_steps (int): how many last steps must be within it (default 10).
        render_mode (str, optional): only ``None`` (no rendering).

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_mbrl  # registers the id
        >>> env = gym.make("mbrl/CartPoleSwingUp-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((4,), (1,))
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> sorted(info)
        ['is_success', 'tip_distance']
    """

    metadata = {"render_modes": [], "render_fps": 10}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        *,
        cart_mass: float = 0.5,
        pole_mass: float = 0.5,
        pole_length: float = 0.5,
        friction: float = 0.1,
        gravity: float = 9.82,
        max_force: float = 10.0,
        dt: float = 0.1,
        substeps: int = 20,
        init_std: float = 0.1,
        cost_width: float = 0.25,
        success_radius: float = 0.1,
        success_steps: int = 10,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(
                f"CartPoleSwingUpEnv has no rendering; got render_mode={render_mode!r}, use None."
            )
        if min(cart_mass, pole_mass, pole_length, dt) <= 0 or substeps < 1:
            raise ValueError(
                "cart_mass, pole_mass, pole_length and dt must be > 0 and substeps >= 1, got "
                f"{cart_mass}, {pole_mass}, {pole_length}, {dt}, {substeps}."
            )
        if max_force < 0 or friction < 0 or init_std < 0:
            raise ValueError(
                f"max_force, friction and init_std must be >= 0, got {max_force}, {friction}, "
                f"{init_std}."
            )
        self.cart_mass = float(cart_mass)
        self.pole_mass = float(pole_mass)
        self.pole_length = float(pole_length)
        self.friction = float(friction)
        self.gravity = float(gravity)
        self.max_force = float(max_force)
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.init_std = float(init_std)
        self.cost_width = float(cost_width)
        self.success_radius = float(success_radius)
        self.success_steps = int(success_steps)
        self.render_mode = render_mode

        self.action_space = gym.spaces.Box(
            -self.max_force, self.max_force, shape=(1,), dtype=np.float32
        )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        self.state = np.zeros(4, dtype=np.float64)
        self._recent_distances: deque[float] = deque(maxlen=self.success_steps)

    # --- physics ---------------------------------------------------------------------------
    def state_derivative(self, state: np.ndarray, force: float) -> np.ndarray:
        """Time derivative of ``state`` ``[..., 4]`` under the constant cart force ``force``."""
        M, m, l, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity
        x_dot, theta, theta_dot = state[..., 1], state[..., 2], state[..., 3]
        s, c = np.sin(theta), np.cos(theta)
        net_force = force - self.friction * x_dot
        denom = 4.0 * (M + m) - 3.0 * m * c**2
        x_ddot = (2.0 * m * l * theta_dot**2 * s + 3.0 * m * g * s * c + 4.0 * net_force) / denom
        theta_ddot = -(
            3.0 * m * l * theta_dot**2 * s * c + 6.0 * (M + m) * g * s + 6.0 * net_force * c
        ) / (l * denom)
        return np.stack([x_dot, x_ddot, theta_dot, theta_ddot], axis=-1)

    def integrate(self, state: np.ndarray, force: float) -> np.ndarray:
        """The state ``dt`` seconds after ``state`` under ``force`` (``substeps`` RK4 steps)."""
        h = self.dt / self.substeps
        f = self.state_derivative
        for _ in range(self.substeps):
            k1 = f(state, force)
            k2 = f(state + 0.5 * h * k1, force)
            k3 = f(state + 0.5 * h * k2, force)
            k4 = f(state + h * k3, force)
            state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return state

    def energy(self, state: np.ndarray) -> np.ndarray:
        """Mechanical energy ``T + V`` in J of ``state`` ``[..., 4]`` (``V = 0`` at the pivot)."""
        M, m, l, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity
        x_dot, theta, theta_dot = state[..., 1], state[..., 2], state[..., 3]
        kinetic = (
            0.5 * (M + m) * x_dot**2
            + 0.5 * m * l * np.cos(theta) * x_dot * theta_dot
            + m * l**2 * theta_dot**2 / 6.0
        )
        return kinetic - 0.5 * m * g * l * np.cos(theta)

    def tip_distance(self, state: np.ndarray) -> np.ndarray:
        """Distance ``d`` in m of the pole tip from the upright target ``(0, l)``."""
        return np.sqrt(self._tip_distance_sq(state))

    def _tip_distance_sq(self, state: np.ndarray) -> np.ndarray:
        l = self.pole_length
        x, theta = state[..., 0], state[..., 2]
        return (x + l * np.sin(theta)) ** 2 + (l * np.cos(theta) + l) ** 2

    def reward_of(self, state: np.ndarray) -> np.ndarray:
        """The saturating reward ``exp(-d^2 / (2 w^2))`` of (next) state ``[..., 4]``."""
        return np.exp(-self._tip_distance_sq(state) / (2.0 * self.cost_width**2))

    # --- gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start hanging down with ``N(0, init_std^2)`` noise, or at ``options["state"]``."""
        super().reset(seed=seed)
        if options is not None and options.get("state") is not None:
            state = np.asarray(options["state"], dtype=np.float64)
            if state.shape != (4,):
                raise ValueError(
                    f"options['state'] must be [x, x_dot, theta, theta_dot], got shape "
                    f"{state.shape}."
                )
            self.state = state.copy()
        else:
            self.state = self.init_std * self.np_random.standard_normal(4)
        self._recent_distances.clear()
        distance = float(self.tip_distance(self.state))
        return self.state.copy(), {"is_success": False, "tip_distance": distance}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the force ``action`` ``[1]`` (clipped to the bounds) for ``dt`` seconds."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (1,):
            raise ValueError(f"action must have shape (1,), got {np.shape(action)}.")
        if not np.isfinite(action).all():
            raise ValueError(f"action must be finite, got {action}.")
        force = float(np.clip(action[0], -self.max_force, self.max_force))
        self.state = self.integrate(self.state, force)
        distance = float(self.tip_distance(self.state))
        self._recent_distances.append(distance)
        is_success = len(self._recent_distances) == self.success_steps and all(
            d < self.success_radius for d in self._recent_distances
        )
        reward = float(self.reward_of(self.state))
        info = {"is_success": bool(is_success), "tip_distance": distance}
        return self.state.copy(), reward, False, False, info

    def render(self) -> None:
        """No rendering (``render_mode`` is always ``None``)."""
        return None

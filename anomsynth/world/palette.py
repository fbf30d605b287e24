"""Per-scene look: season, light, sky and haze colours, material colours (RGB floats in [0, 1])."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SEASONS = ("summer", "spring", "late-summer", "autumn")

FOLIAGE = {  # canopy / bush colours per season (a few, mixed per object)
    "summer": [(0.16, 0.26, 0.09), (0.22, 0.32, 0.12), (0.12, 0.2, 0.08), (0.26, 0.34, 0.14)],
    "spring": [(0.28, 0.42, 0.14), (0.34, 0.46, 0.18), (0.2, 0.32, 0.1), (0.4, 0.5, 0.22)],
    "late-summer": [(0.24, 0.3, 0.12), (0.32, 0.34, 0.16), (0.18, 0.24, 0.1), (0.38, 0.36, 0.2)],
    "autumn": [(0.5, 0.32, 0.1), (0.55, 0.45, 0.15), (0.36, 0.24, 0.1), (0.25, 0.3, 0.12),
               (0.6, 0.25, 0.08)],
}
GRASS = {
    "summer": (0.3, 0.4, 0.15), "spring": (0.34, 0.5, 0.16),
    "late-summer": (0.5, 0.48, 0.26), "autumn": (0.42, 0.4, 0.22),
}
GROUND = {  # RUGD class name -> base colour
    "dirt": (0.46, 0.35, 0.25), "sand": (0.7, 0.63, 0.5), "gravel": (0.52, 0.5, 0.46),
    "mulch": (0.32, 0.21, 0.14), "rock-bed": (0.47, 0.46, 0.43), "asphalt": (0.27, 0.27, 0.28),
    "concrete": (0.64, 0.63, 0.6), "water": (0.2, 0.24, 0.23),
}
# colours for man-made anomalies, chosen to overlap the natural palette (grey, brown, dark green...)
ARTIFICIAL = [
    (0.45, 0.45, 0.44), (0.3, 0.3, 0.3), (0.2, 0.28, 0.15), (0.4, 0.3, 0.2), (0.35, 0.36, 0.2),
    (0.82, 0.82, 0.8), (0.1, 0.1, 0.11), (0.5, 0.12, 0.1), (0.2, 0.28, 0.5), (0.6, 0.5, 0.35),
    (0.78, 0.45, 0.12), (0.55, 0.55, 0.5), (0.25, 0.2, 0.15), (0.3, 0.4, 0.3),
]
WOOD = [(0.42, 0.3, 0.2), (0.5, 0.4, 0.28), (0.35, 0.3, 0.26), (0.55, 0.5, 0.42), (0.3, 0.22, 0.15)]


@dataclass
class Look:
    season: str
    zenith: np.ndarray  # (3,) sky colour at the top
    horizon: np.ndarray  # (3,) sky colour at the horizon, also the haze colour
    overcast: float  # 0 clear .. 1 white sky
    exposure: float
    white_balance: np.ndarray  # (3,) channel gains
    fog_distance: float  # metres; haze = 1 - exp(-Z / fog_distance)
    sun: tuple[float, float]  # sun position in scene units (x, y)
    sun_strength: float
    dapple: float  # strength of light/shadow patches

    def grass(self) -> np.ndarray:
        return np.array(GRASS[self.season], np.float32)

    def haze(self, color, distance: float) -> np.ndarray:
        """Mix ``color`` (3,) or (..., 3) toward the horizon colour with distance (metres)."""
        f = 1.0 - np.exp(-max(distance, 0.0) / self.fog_distance)
        return np.asarray(color, np.float32) * (1 - f) + self.horizon * f


def random_look(rng: np.random.Generator, aspect: float, horizon: float) -> Look:
    """Draw a season and a light setting."""
    season = SEASONS[rng.choice(len(SEASONS), p=[0.45, 0.15, 0.2, 0.2])]
    overcast = float(rng.beta(1.2, 1.2))
    clear_zenith = np.array([0.3, 0.5, 0.85]) * rng.uniform(0.85, 1.1)
    grey = np.array([0.78, 0.8, 0.82]) * rng.uniform(0.85, 1.15)
    zenith = clear_zenith * (1 - overcast) + grey * overcast
    horizon_color = np.array([0.82, 0.86, 0.9]) * (1 - overcast) + grey * 1.05 * overcast
    warm = rng.uniform(-0.06, 0.08)  # evening light is warmer
    white_balance = np.array([1 + warm, 1.0, 1 - warm]) * rng.uniform(0.97, 1.03, 3)
    return Look(
        season=season,
        zenith=np.clip(zenith, 0, 1).astype(np.float32),
        horizon=np.clip(horizon_color, 0, 1).astype(np.float32),
        overcast=overcast,
        exposure=float(rng.uniform(0.75, 1.3)),
        white_balance=white_balance.astype(np.float32),
        fog_distance=float(rng.uniform(40, 250)),
        sun=(float(rng.uniform(-0.2, aspect + 0.2)), float(rng.uniform(-0.3, horizon))),
        sun_strength=float(rng.uniform(0.0, 0.8) * (1 - overcast)),
        dapple=float(rng.uniform(0.0, 0.35)),
    )


def jitter(rng: np.random.Generator, color, amount: float = 0.08) -> np.ndarray:
    """A colour with random brightness and hue jitter, (3,) float32."""
    color = np.asarray(color, np.float32)
    out = color * rng.uniform(1 - amount * 1.5, 1 + amount * 1.5) * (1 + rng.normal(0, amount / 2, 3))
    return np.clip(out, 0, 1).astype(np.float32)

"""The cloud's inference attacks (pure Python, no rclpy)."""

from .ho_kalman import HoKalmanResult, block_hankel, ho_kalman
from .result import AttackRefused, AttackResult, gap_rank

__all__ = ["AttackRefused", "AttackResult", "HoKalmanResult", "block_hankel", "gap_rank", "ho_kalman"]

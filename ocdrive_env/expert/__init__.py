"""The privileged expert: drives from the simulator state, like GTA V's navigation AI in the paper.

It lives in ``ocdrive_env`` because it is part of the world's privileged machinery (the env's
``expert_labels=True`` asks it for the action of every frame).

It is the demonstrator of every dataset, the reference row of every results table, the driver
that takes over during interventions and the labeller of DAgger, so it must be near-perfect and
must be able to start from any state (mid-intersection, off the lane, just after a crash).

How it drives, each frame (:meth:`Expert.act`, :mod:`.driver`):

1. **Route** (:mod:`.route`). It keeps a list of lanes ahead (the lane under the car first) and
   extends it at each intersection with the turn of the world's planned route (a seeded random
   path, :mod:`ocdrive_env.world.route_plan`, the one the ``command`` observation announces). It
   re-localises on the route every frame, and re-plans from the nearest lane running its way
   when it is more than a few metres off the route (after noise, a crash or a take-over).
2. **Steering.** Pure pursuit on the route's centre line: the curvature of the circle through
   the rear axle and a point ``lookahead`` metres ahead, turned into a steering angle by the
   bicycle model. On the highway a lane change (:mod:`.lane_change`) is a switch of the route
   to the next lane with a longer look-ahead.
3. **Speed.** The speed limit, lowered before curves (a lateral-acceleration cap), and the
   Intelligent Driver Model (the same law as the traffic) against the nearest of: a vehicle or
   pedestrian in its corridor now or in the next seconds (:mod:`.obstacles`: every road user's
   future is predicted: vehicles along their own routes, pedestrians straight ahead), the stop
   line of an intersection it may not enter yet, and a zebra crossing with someone on it.
4. **Right of way** (:mod:`.right_of_way`). At a stop line it enters only when no traffic holds
   or occupies a conflicting path, no vehicle with higher priority is about to, the exit
   crosswalk is clear and the exit lane has room (the rules the traffic itself obeys); after
   waiting ``max_wait_s`` it stops yielding to approaching traffic but still needs every
   conflicting path free. On the highway it changes lanes past a slower leader when the gaps
   ahead and behind are safe.

**The relevant object.** Every constraint on the speed names the object behind it, as agent ids
(those of :meth:`~ocdrive_env.world.sim.World.agents` and ``info["gt_boxes"]["ids"]``): a vehicle
or pedestrian in the corridor its own id, a red or yellow light the ids of its signal's heads, a
busy crosswalk the pedestrians in the ego's stretch of it, a stop line the ego may not cross yet
nothing (a rule, not something to see). The constraint that binds (its IDM acceleration is the
lowest, below the free one) is the frame's *relevant object*,
:attr:`ExpertState.relevant <ocdrive_env.expert.config.ExpertState>`: ``()`` while driving
free, slowing for a curve, or held by a plain stop line. :mod:`.relevance` finds it in the box
rows; the env reports it in ``info`` (``relevant_id``, ``relevant_box``) with ``expert_labels``.

The output is the continuous command ``(throttle, steer, brake)``; :func:`discretise`
(:mod:`.config`) maps it to one of the 9 actions of :mod:`ocdrive_env.control` with the
documented thresholds of :class:`ExpertConfig`.

The expert meets the drivers' protocol of ``ocdrive_agents.drivers``: ``reset(env, seed)`` then
``act(obs, env)`` per frame (here a continuous command, an array of 3).
"""

from .config import EGO, ExpertConfig, ExpertState, command_curvature, discretise
from .driver import Expert, world_of

__all__ = ["Expert", "ExpertConfig", "ExpertState", "discretise", "command_curvature", "world_of", "EGO"]

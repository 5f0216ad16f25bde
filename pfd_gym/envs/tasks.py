"""Meta-World task names, their language instructions and their scripted experts."""

from __future__ import annotations

from typing import Any

#: One short imperative instruction per Meta-World v3 task. These are the
#: language inputs of language-conditioned policies (and `info["task"]`), so
#: tasks that share a scene (drawer open / close, window open / close) must
#: read differently.
TASK_DESCRIPTIONS: dict[str, str] = {
    "assembly-v3": "put the ring onto the peg",
    "basketball-v3": "put the ball into the hoop",
    "bin-picking-v3": "move the puck from one bin to the other",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button on the wall",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "press the coffee machine button",
    "coffee-pull-v3": "pull the mug out of the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "take the ring off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door",
    "hand-insert-v3": "put the gripper into the hole",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-open-v3": "turn the faucet on",
    "faucet-close-v3": "turn the faucet off",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the side handle down",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the side handle up",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the puck out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "push the box with the stick",
    "stick-pull-v3": "pull the box with the stick",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal behind the wall",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the red goal",
    "reach-wall-v3": "reach the goal behind the wall",
    "shelf-place-v3": "place the puck on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "open the window",
    "window-close-v3": "close the window",
}

TASKS: tuple[str, ...] = tuple(TASK_DESCRIPTIONS)

# Expert class names follow "Sawyer<CamelCaseTask>V3Policy" except these.
_EXPERT_NAME_EXCEPTIONS = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}


def check_task(task: str) -> str:
    """Return `task` if it is a known Meta-World v3 task, else raise ValueError."""
    if task not in TASK_DESCRIPTIONS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return task


def expert_class_name(task: str) -> str:
    """Name of the `metaworld.policies` class that solves `task`."""
    check_task(task)
    if task in _EXPERT_NAME_EXCEPTIONS:
        return _EXPERT_NAME_EXCEPTIONS[task]
    words = task.removesuffix("-v3").split("-")
    return "Sawyer" + "".join(w.capitalize() for w in words) + "V3Policy"


def make_expert(task: str) -> Any:
    """Return Meta-World's scripted expert for `task`.

    The expert reads the privileged 39-number Meta-World state (`info["state"]`
    of the pfd_gym env), not the image: `expert.get_action(info["state"])`.
    """
    import metaworld.policies as policies  # imported lazily: it pulls in mujoco

    return getattr(policies, expert_class_name(task))()

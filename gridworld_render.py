"""The grid-world's pictures for GridWorld.render() (envs.py imports this module when one is asked for): the text
grid of render_mode "ansi" (and "human", which prints it) and the small RGB picture of "rgb_array", drawn from the
env's state (positions, consumed resources, failed agents)."""

import numpy as np

import envs


def ansi(env) -> str:
    """Text grid: '.' empty, '*' resource, 'x' consumed resource, agent letters (capital = malfunctioning)."""
    grid = [["."] * env.n_cols for _ in range(env.n_rows)]
    for k, (r, c) in enumerate(env.resource_cells):
        grid[r][c] = "x" if env._consumed[k] else "*"
    for i, cell in enumerate(env._pos):
        r, c = divmod(cell, env.n_cols)
        grid[r][c] = env._letters[i].upper() if i in env._failed else env._letters[i]
    header = f"step {env._t}/{env.max_steps}, resources left {env._left}"
    if env._failed:
        header += f", malfunctioning: {', '.join(env.failed)}"
    return "\n".join([header] + [" ".join(row) for row in grid])


def rgb(env, cell: int = 32) -> np.ndarray:
    """A small picture: coloured agent squares, gold diamonds (resources; grey outline once consumed),
    and a black cross on the malfunctioning agent."""
    img = np.full((env.n_rows * cell + 1, env.n_cols * cell + 1, 3), 245, dtype=np.uint8)
    img[::cell, :] = 200
    img[:, ::cell] = 200
    yy, xx = np.mgrid[0:cell, 0:cell]
    dist = np.abs(yy - cell / 2) + np.abs(xx - cell / 2)
    full, ring = dist <= 0.36 * cell, (dist <= 0.36 * cell) & (dist >= 0.28 * cell)
    inset = cell // 5
    cross = (np.abs(yy - xx) <= 1) | (np.abs(yy + xx - (cell - 1)) <= 1)
    cross &= (yy >= inset) & (yy < cell - inset) & (xx >= inset) & (xx < cell - inset)
    for k, (r, c) in enumerate(env.resource_cells):
        patch = img[r * cell + 1 : (r + 1) * cell, c * cell + 1 : (c + 1) * cell]
        if env._consumed[k]:
            patch[ring[1:, 1:]] = (160, 160, 160)
        else:
            patch[full[1:, 1:]] = (230, 180, 20)
    for i, pos in enumerate(env._pos):
        r, c = divmod(pos, env.n_cols)
        patch = img[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell]
        patch[inset : cell - inset, inset : cell - inset] = envs.AGENT_COLOURS[env.possible_agents[i]]
        if i in env._failed:
            patch[cross] = 0
    return img

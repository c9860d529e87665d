env:
  game: chaser
model:
  critic: dynamic

env:
  game: jumper
model:
  critic: dynamic

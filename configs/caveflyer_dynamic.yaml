env:
  game: caveflyer
model:
  critic: dynamic

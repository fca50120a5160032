defaults:
  - /schema/backbone@_here_
  - _self_

name: lstm

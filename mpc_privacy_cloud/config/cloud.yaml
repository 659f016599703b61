cloud:
  ros__parameters: {}

eavesdropper:
  ros__parameters: {}

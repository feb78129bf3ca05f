# @package prompt
# The text prompt (navllm/models/prompt.py). Each paraphrase is a sentence with {goal} and
# {inputs}; {inputs} lists the soft-token / text blocks the variant has, each introduced by
# that paraphrase's own noun:
#   image   -> "<noun> <Img><ImageHere></Img>"            (observation tokens)
#   history -> "<noun> <History><HistoryHere></History>"  (history tokens)
#   probs   -> "<noun> <ActionProb>...</ActionProb>"       (the collector's suggestion, as text)
# Training samples a paraphrase with a seeded RNG; evaluation always uses the first (the paper's).
# The LLM sees wrapper.format(prompt=...) followed by the answer (MiniGPT-4's chat wrapper).
# The schema, PromptConfig (navllm/models/prompt.py), gives these values' types and ranges.
defaults:
  - prompt_schema
  - _self_

wrapper: "###Human: {prompt} ###Assistant: "
paraphrases:
  - text: "Imagine you are a robot, and you are navigating to find {goal}. With {inputs}, please plan out your following action."
    image: current observation
    history: history tokens
    probs: suggested actions probabilities
  - text: "You are a robot searching a house for {goal}. Given {inputs}, decide on your next action."
    image: the current view
    history: the history tokens
    probs: the suggested action probabilities
  - text: "Pretend you are a mobile robot looking for {goal}. Using {inputs}, choose what to do next."
    image: your current observation
    history: your history tokens
    probs: the proposed action probabilities
  - text: "As a robot exploring an indoor scene to locate {goal}, consider {inputs}, and plan your next move."
    image: the present observation
    history: the history tokens
    probs: the recommended action probabilities
  - text: "Suppose you are a robot whose goal is to find {goal}. Based on {inputs}, work out the action to take next."
    image: the observation you see now
    history: the tokens summarising your history
    probs: the suggested probabilities of each action
  - text: "You are a navigation robot and your target is {goal}. Taking into account {inputs}, please determine your next action."
    image: the current image
    history: the history tokens
    probs: the action probabilities suggested to you
  - text: "Think of yourself as a robot navigating towards {goal}. With {inputs}, plan the action you will take next."
    image: what you currently observe
    history: the history of your trip
    probs: the suggested action probabilities
  - text: "Acting as a robot that must reach {goal}, look at {inputs}, and then decide how to move next."
    image: the current observation
    history: the history tokens
    probs: the suggested probabilities for the actions
  - text: "You are a robot tasked with finding {goal} in a home. Considering {inputs}, what should your following action be?"
    image: the current observation
    history: the history tokens
    probs: the suggested action probabilities
  - text: "Imagine being a robot on a search for {goal}. From {inputs}, plan out the next action."
    image: the observation in front of you
    history: your history tokens
    probs: the suggested action probabilities
  - text: "You, a robot, are navigating to find {goal}. Given {inputs}, please select your next action."
    image: the current visual observation
    history: the collected history tokens
    probs: the suggested probabilities of the actions
  - text: "Picture yourself as a robot trying to find {goal}. Using {inputs}, plan your following step."
    image: the current observation
    history: the history tokens
    probs: the suggested actions probabilities
